"""`swarmnav bench train`: end-to-end training throughput (rollouts and updates together)."""

from __future__ import annotations

import math
import tempfile
import time
from dataclasses import replace

import torch

from swarmnav.runtime.errors import SwarmnavError
from swarmnav.train.config import BASELINE_ALGORITHMS, MAPPOConfig, curriculum_preset
from swarmnav.train.mappo import MAPPOTrainer
from swarmnav.train.networks import GraphActor, actor_flops_per_agent, count_parameters


class LiteralActor(torch.nn.Module):
    """The same actor computing K_ij and V_ij for every slot, as the paper writes it: the reference
    that the factorised form (train/networks.py) is measured against. Same parameters, same outputs."""

    def __init__(self, actor: GraphActor) -> None:
        super().__init__()
        self.actor = actor

    def forward(self, self_features, node_features, edge_features, mask):
        enc = self.actor.encoder
        slots = torch.cat([node_features, edge_features], dim=-1)
        h = torch.relu(enc.embed(self_features))
        for layer in enc.layers:
            w_key, w_value = layer.slot_weights()
            keys = slots @ w_key.t() + layer.key.bias
            values = slots @ w_value.t() + layer.value.bias
            logits = torch.einsum("bkh,bh->bk", keys, layer.query(h)) / math.sqrt(layer.hidden_dim)
            alpha = torch.softmax(logits.masked_fill(~mask, -1e9), dim=-1) * mask
            h = torch.relu(torch.einsum("bk,bkh->bh", alpha, values)) + h
        return self.actor.head(torch.cat([h, self_features], dim=-1))


def actor_cost_per_agent(batch: int = 1024, k: int = 24, repeats: int = 30, threads: int = 2) -> dict:
    """Median per-agent cost of one actor forward and forward+backward+Adam step, both forms."""
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    x = (torch.randn(batch, 6), torch.randn(batch, k, 14), torch.randn(batch, k, 7), torch.rand(batch, k) > 0.3)
    out = {}
    for name, net in (("factorised", GraphActor()), ("literal", LiteralActor(GraphActor()))):
        with torch.no_grad():
            for _ in range(5):
                net(*x)
            fwd = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                net(*x)
                fwd.append(time.perf_counter() - t0)
        opt = torch.optim.Adam(net.parameters())
        fb = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            net(*x).pow(2).mean().backward()
            opt.step()
            opt.zero_grad()
            fb.append(time.perf_counter() - t0)
        out[name] = {
            "forward_us_per_agent": sorted(fwd)[len(fwd) // 2] / batch * 1e6,
            "forward_backward_us_per_agent": sorted(fb)[len(fb) // 2] / batch * 1e6,
        }
    out["parameters"] = count_parameters(GraphActor())
    out["flops_per_agent_factorised"] = actor_flops_per_agent(64, 2, k)
    out["flops_per_agent_literal"] = 2 * (6 * 64 + 2 * (64 * 64 + 2 * k * 21 * 64 + 2 * k * 64) + 70 * 64 + 64 * 64 + 64 * 3)
    out["batch"], out["k"], out["torch_threads"] = batch, k, threads
    return out


EAGER_FIGURES = ("updates", "env_steps", "env_steps_per_s", "rollout_s", "update_s", "rollout_env_steps_per_s",
                 "projected_5m_min")  # fmt: skip


def bench_train(
    algo: str = "ec-informappo", seconds: float = 60.0, scenario: str = "hard", compile: bool = False,
    threads: int | None = None, update_procs: int | None = None, rollout_procs: int | None = None,
) -> dict:  # fmt: skip
    """Run whole updates (rollout + PPO epochs) on `scenario` for about `seconds` and time them.

    With ``compile`` the same updates run a second time with torch.compile and the fused Adam, alternating
    update by update with the eager ones so that both see the same machine load; the figures of the default
    (eager) configuration stay at the top level, the compiled ones go under "compiled". The first update of
    each is a warm-up (the compilation is in it) and is not counted. With ``update_procs`` a further configuration,
    the fastest of those (compiled if asked) with its update in that many processes, alternates with them
    (its figures under "shared", its speed-up over the same configuration in one process as "shared_speedup").
    With ``rollout_procs`` one more, the last of those with its worlds stepped in that many processes ("parallel",
    and "parallel_speedup" over that last one).
    The baselines are timed by bench_baseline_train.
    """
    if algo in BASELINE_ALGORITHMS:
        if compile:
            raise SwarmnavError(f"bench train --compile applies to ec-informappo and informappo, not {algo}")
        return bench_baseline_train(algo, seconds, scenario)
    config = MAPPOConfig(algo=algo)
    if threads is not None:
        config = replace(config, torch_threads=threads)
    configs = {"eager": config, **({"compiled": replace(config, compile=True)} if compile else {})}
    single = "compiled" if compile else "eager"  # what the shared configuration is compared with
    if update_procs is not None:
        configs["shared"] = replace(configs[single], update_procs=update_procs)
    last = list(configs)[-1]  # what the parallel-worlds configuration is compared with
    if rollout_procs is not None:
        configs["parallel"] = replace(configs[last], rollout_procs=rollout_procs)
    timings = {name: {"rollout_s": 0.0, "update_s": 0.0, "env_steps": 0, "updates": 0} for name in configs}
    with tempfile.TemporaryDirectory() as tmp:
        trainers = {name: MAPPOTrainer(c, curriculum_preset("none", scenario, 10**9), seed=0, out_dir=f"{tmp}/{name}")
                    for name, c in configs.items()}  # fmt: skip
        try:
            for name, trainer in trainers.items():
                trainer._open_stage(0)
                t0 = time.perf_counter()
                trainer._update(trainer._rollout(), 1.0)
                timings[name]["first_update_s"] = time.perf_counter() - t0
            while min(t["rollout_s"] + t["update_s"] for t in timings.values()) < seconds:
                for name, trainer in trainers.items():
                    t0 = time.perf_counter()
                    buf = trainer._rollout()
                    t1 = time.perf_counter()
                    trainer._update(buf, 1.0)
                    t2 = time.perf_counter()
                    timing = timings[name]
                    timing["rollout_s"] += t1 - t0
                    timing["update_s"] += t2 - t1
                    timing["env_steps"] += buf["rewards"].shape[0] * trainer.world.n_worlds
                    timing["updates"] += 1
        finally:
            for trainer in trainers.values():
                trainer.close()
    for timing in timings.values():
        rate = timing["env_steps"] / (timing["rollout_s"] + timing["update_s"])
        timing["env_steps_per_s"] = rate
        timing["rollout_env_steps_per_s"] = timing["env_steps"] / timing["rollout_s"]
        timing["projected_5m_min"] = 5_000_000 / rate / 60
    eager = timings["eager"]
    figures = {
        "algo": algo,
        "scenario": scenario,
        **{key: eager[key] for key in EAGER_FIGURES},
        "torch_threads": config.torch_threads,
        "n_worlds": config.n_worlds,
        "ppo_epochs": config.ppo.ppo_epochs,
    }
    if compile:
        figures["compiled"] = timings["compiled"]
        figures["compiled_speedup"] = timings["compiled"]["env_steps_per_s"] / eager["env_steps_per_s"]
    if update_procs is not None:
        figures["shared"] = {"update_procs": update_procs, "compiled": compile, **timings["shared"]}
        figures["shared_speedup"] = timings["shared"]["env_steps_per_s"] / timings[single]["env_steps_per_s"]
    if rollout_procs is not None:
        figures["parallel"] = {"rollout_procs": rollout_procs, "update_procs": configs[last].update_procs,
                               "compiled": compile, **timings["parallel"]}  # fmt: skip
        figures["parallel_speedup"] = timings["parallel"]["env_steps_per_s"] / timings[last]["env_steps_per_s"]
    figures["actor_cost"] = actor_cost_per_agent()
    return figures


def bench_baseline_train(algo: str, seconds: float = 60.0, scenario: str = "hard") -> dict:
    """End-to-end env steps/s of RMAPPO (rollout + PPO epochs) or RMADDPG / RMATD3 (collection interleaved
    with gradient steps at the default update-to-data ratio), with the default configuration.

    The first iteration is not counted: for RMAPPO a warm-up, for the off-policy algorithms the random
    warm-up that fills the replay (shortened to that one iteration here)."""
    from swarmnav.train.baseline_config import baseline_config
    from swarmnav.train.offpolicy import OffPolicyTrainer
    from swarmnav.train.rmappo import RMAPPOTrainer

    off_policy = algo != "rmappo"
    config = baseline_config(algo)
    if off_policy:
        config = replace(config, random_warmup_env_steps=config.steps_per_iteration * config.n_worlds)
    trainer_class = OffPolicyTrainer if off_policy else RMAPPOTrainer
    with tempfile.TemporaryDirectory() as tmp:
        trainer = trainer_class(config, curriculum_preset("none", scenario, 10**9), seed=0, out_dir=tmp)
        try:
            trainer.iterate()  # warm-up
            elapsed, env_steps, iterations = 0.0, 0, 0
            gradient_steps_before = trainer.counters["critic_updates"] if off_policy else 0
            while elapsed < seconds:
                t0 = time.perf_counter()
                steps, _ = trainer.iterate()
                elapsed += time.perf_counter() - t0
                trainer.progress.env_steps += steps
                env_steps += steps
                iterations += 1
            figures = {"algo": algo, "scenario": scenario, "iterations": iterations, "env_steps": env_steps,
                       "env_steps_per_s": env_steps / elapsed, "projected_5m_min": 5_000_000 / (env_steps / elapsed) / 60,
                       "torch_threads": config.torch_threads, "n_worlds": config.n_worlds,
                       "uavs": trainer.n_agents}  # fmt: skip
            if off_policy:
                gradient_steps = trainer.counters["critic_updates"] - gradient_steps_before
                t0 = time.perf_counter()
                for _ in range(20):
                    trainer.gradient_step()
                figures.update({
                    "gradient_steps": gradient_steps,
                    "env_steps_per_gradient_step": config.env_steps_per_gradient_step,
                    "agent_transitions_per_gradient_step": config.sequences_per_batch(trainer.n_agents) * config.chunk_length
                    * trainer.n_agents,
                    "gradient_step_ms": (time.perf_counter() - t0) / 20 * 1000,
                })  # fmt: skip
            else:
                figures["ppo_epochs"] = config.ppo.ppo_epochs
        finally:
            trainer.close()
    return figures
