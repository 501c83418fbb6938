"""`swarmnav bench train`: end-to-end training throughput (rollouts and updates together)."""

from __future__ import annotations

import math
import tempfile
import time

import torch

from swarmnav.train.config import MAPPOConfig, curriculum_preset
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


def bench_train(algo: str = "ec-informappo", seconds: float = 60.0, scenario: str = "hard") -> dict:
    """Run whole updates (rollout + PPO epochs) on `scenario` for about `seconds` and time them.

    The first update is a warm-up and is not counted.
    """
    config = MAPPOConfig(algo=algo)
    with tempfile.TemporaryDirectory() as tmp:
        trainer = MAPPOTrainer(config, curriculum_preset("none", scenario, 10**9), seed=0, out_dir=tmp)
        try:
            trainer._open_stage(0)
            rollout_s, update_s, env_steps, updates = 0.0, 0.0, 0, 0
            t_end = None
            while True:
                t0 = time.perf_counter()
                buf = trainer._rollout()
                t1 = time.perf_counter()
                trainer._update(buf, 1.0)
                t2 = time.perf_counter()
                if t_end is None:  # warm-up
                    t_end = t2 + seconds
                    continue
                rollout_s += t1 - t0
                update_s += t2 - t1
                env_steps += buf["rewards"].shape[0] * trainer.world.n_worlds
                updates += 1
                if t2 >= t_end:
                    break
        finally:
            trainer.close()
    rate = env_steps / (rollout_s + update_s)
    cost = actor_cost_per_agent()
    return {
        "algo": algo,
        "scenario": scenario,
        "updates": updates,
        "env_steps": env_steps,
        "env_steps_per_s": rate,
        "rollout_s": rollout_s,
        "update_s": update_s,
        "rollout_env_steps_per_s": env_steps / rollout_s,
        "projected_5m_min": 5_000_000 / rate / 60,
        "torch_threads": config.torch_threads,
        "n_worlds": config.n_worlds,
        "ppo_epochs": config.ppo_epochs,
        "actor_cost": cost,
    }
