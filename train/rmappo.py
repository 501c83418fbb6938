"""RMAPPO: recurrent MAPPO on the flat observation, the paper's on-policy baseline (marlbenchmark/on-policy).

One GRU actor shared by all agents acts on each agent's flat observation (train/recurrent.py);
one GRU critic, shared too, values each agent from the concatenation of every agent's
observation (own first), so there is one value per agent: rewards are per agent. The PPO
pieces are MAPPOTrainer's (ValueNorm, GAE, clipped surrogate, clipped Huber value loss).

Recurrence: the rollout stores each step's observation and the hidden states that actor and
critic entered it with (already zero where an episode starts). An update cuts every
(world, agent) series of the rollout into chunks of `chunk_length` steps; a chunk replays from
its stored hidden state and resets to zero at every episode start inside it (chunked BPTT).
Hidden states carry over from one rollout to the next and are in the checkpoint, so a resumed
run continues exactly.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.graph import NeighbourGraph
from swarmnav.sim_hil.scenario import DEFAULT_PLACEMENT
from swarmnav.train.baseline_config import RMAPPOConfig
from swarmnav.train.checkpoint import save_atomic
from swarmnav.train.config import Curriculum
from swarmnav.train.mappo import (
    ValueNorm,
    clipped_value_loss,
    compute_gae,
    gaussian_entropy,
    ppo_policy_loss,
    ppo_step,
    scheduled_lr_fraction,
)
from swarmnav.train.recurrent import (
    RecurrentGaussianActor,
    RecurrentValueCritic,
    centralised,
    flat_observation,
    flat_observation_dim,
    own_first_order,
)
from swarmnav.train.runner import (
    RECURRENT_TRAINING_KIND,
    RecurrentCurriculumTrainer,
    common_checkpoint,
    curriculum_of,
    load_run_file,
    placement_of,
    restore_common,
)


class RMAPPOTrainer(RecurrentCurriculumTrainer):
    """Trains the recurrent actor and critic over a curriculum; ``out_dir`` holds logs and checkpoints."""

    def __init__(
        self,
        config: RMAPPOConfig,
        curriculum: Curriculum,
        seed: int,
        out_dir: str | Path,
        *,
        n_uavs: int | None = None,
        placement: str = DEFAULT_PLACEMENT,
        checkpoint_every_updates: int = 10,
    ) -> None:
        super().__init__(
            config, curriculum, seed, out_dir, n_uavs=n_uavs, placement=placement,
            checkpoint_every_updates=checkpoint_every_updates,
        )  # fmt: skip
        self.n_agents = self.world_config(0).n_uavs  # the same in every stage
        self.obs_dim = flat_observation_dim(config.k)
        actor = RecurrentGaussianActor(self.obs_dim, config.hidden_dim, config.action_squash, config.recurrence)
        self.actor = actor.to(self.device)
        critic_dim = self.obs_dim * (self.n_agents if config.critic_input == "central" else 1)
        self.critic = RecurrentValueCritic(critic_dim, config.hidden_dim, config.recurrence).to(self.device)
        self.value_norm = ValueNorm().to(self.device)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=config.ppo.actor_lr, eps=1e-5)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=config.ppo.critic_lr, eps=1e-5)
        self._reset_memory()

    # -- worlds ---------------------------------------------------------------------------------
    def _reset_memory(self) -> None:
        """Every world starts an episode at its next step: zero hidden states."""
        rows, h = self.config.n_worlds * self.n_agents, self.config.hidden_dim
        self.actor_h = torch.zeros(rows, h, device=self.device)
        self.critic_h = torch.zeros(rows, h, device=self.device)
        self.first = np.ones(self.config.n_worlds, np.float32)  # 1 where the next step starts an episode

    def _observe(self, graph: NeighbourGraph) -> tuple[torch.Tensor, torch.Tensor]:
        """Flat observations (B * N, D) and the critic's inputs: centralised (B * N, N * D), or the same as the actor's."""
        B, N = self.config.n_worlds, self.n_agents
        x = torch.from_numpy(flat_observation(graph, self.config.flat_layout).reshape(B, N, self.obs_dim)).to(self.device)
        if self.config.critic_input == "local":
            return x.reshape(B * N, -1), x.reshape(B * N, -1)
        return x.reshape(B * N, -1), centralised(x).reshape(B * N, -1)

    # -- one update ----------------------------------------------------------------------------
    def _rollout(self) -> dict[str, np.ndarray]:
        cfg, world = self.config, self.world
        assert world is not None and self.graph is not None
        T, B, N, D, H = cfg.rollout_steps(self.n_agents), cfg.n_worlds, self.n_agents, self.obs_dim, cfg.hidden_dim
        buf = {
            "obs": np.zeros((T, B, N, D), np.float32),
            "first": np.zeros((T, B), np.float32),
            "actor_h": np.zeros((T, B, N, H), np.float32),  # entering step t, zero where an episode starts
            "critic_h": np.zeros((T, B, N, H), np.float32),
            "u": np.zeros((T, B, N, 3), np.float32),
            "log_prob": np.zeros((T, B, N), np.float32),
            "values": np.zeros((T + 1, B, N), np.float32),
            "rewards": np.zeros((T, B, N), np.float32),
            "dones": np.zeros((T, B, N), np.float32),
            "alive": np.zeros((T, B, N), np.float32),  # death masking, as MAPPOTrainer (train/mappo.py)
        }
        graph = self.graph
        alive = world.alive
        with torch.no_grad():
            for t in range(T):
                buf["alive"][t] = alive
                x, central = self._observe(graph)
                first = torch.from_numpy(np.repeat(self.first, N)).to(self.device)
                keep = (1.0 - first)[:, None]
                buf["obs"][t] = x.cpu().numpy().reshape(B, N, D)
                buf["first"][t] = self.first
                buf["actor_h"][t] = (self.actor_h * keep).cpu().numpy().reshape(B, N, H)
                buf["critic_h"][t] = (self.critic_h * keep).cpu().numpy().reshape(B, N, H)
                mu, self.actor_h = self.actor.step(x, self.actor_h, first)
                value, self.critic_h = self.critic.step(central, self.critic_h, first)
                std = self.actor.std()
                noise = torch.randn(mu.shape, generator=self.action_rng).to(self.device)
                u = mu + std * noise
                buf["u"][t] = u.cpu().numpy().reshape(B, N, 3)
                buf["log_prob"][t] = self.actor.log_prob(u, mu, std).cpu().numpy().reshape(B, N)
                buf["values"][t] = self.value_norm.denormalize(value).cpu().numpy().reshape(B, N)
                step = world.step(self.actor.action(u).cpu().numpy().reshape(B, N, 3))
                buf["rewards"][t] = step.rewards
                alive = step.alive
                buf["dones"][t] = step.done[:, None] | (buf["alive"][t] > 0) & ~alive  # no bootstrap past a crash
                self.first = step.done.astype(np.float32)
                self.recent.extend(r for _, r in step.finished)
                self.seeds.record(r for _, r in step.finished)
                graph = step.graph
            # Bootstrap value of the step after the rollout; its hidden-state update belongs to the next rollout.
            _, central = self._observe(graph)
            first = torch.from_numpy(np.repeat(self.first, N)).to(self.device)
            value, _ = self.critic.step(central, self.critic_h, first)
            buf["values"][T] = self.value_norm.denormalize(value).cpu().numpy().reshape(B, N)
        self.graph = graph
        adv, ret = compute_gae(buf["rewards"], buf["values"], buf["dones"], cfg.ppo.gamma, cfg.ppo.gae_lambda)
        buf["advantages"], buf["returns"] = adv, ret
        return buf

    def _chunk_tensors(self, buf: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        """The rollout as tensors on the device, normalised targets and advantages included."""
        cfg, dev = self.config, self.device
        data = {name: torch.from_numpy(buf[name]).to(dev) for name in buf if name not in ("values", "rewards", "dones")}
        data["old_values"] = torch.from_numpy(buf["values"][:-1]).to(dev)
        flying = data["alive"] > 0  # a crashed agent's steps inform neither the statistics nor the losses
        self.value_norm.update(data["returns"][flying] if flying.any() else data["returns"])
        data["norm_returns"] = self.value_norm.normalize(data["returns"])
        data["norm_old_values"] = self.value_norm.normalize(data["old_values"])
        if cfg.ppo.advantage_norm:
            adv = data["advantages"]
            live = adv[flying] if flying.sum() > 1 else adv
            data["advantages"] = (adv - live.mean()) / (live.std() + 1e-8)
        return data

    def _chunk_forward(self, data: dict[str, torch.Tensor], chunks: torch.Tensor) -> dict[str, torch.Tensor]:
        """Replay the chunks (flat index over (chunk start, world, agent)) through actor and critic.

        Returns per chunk step (M, L): mu (M, L, 3), values, and the rollout's u, log_prob, advantages,
        normalised returns and old values for the same steps."""
        L = self.config.chunk_length
        B, N = self.config.n_worlds, self.n_agents
        start, rest = chunks // (B * N), chunks % (B * N)
        world, agent = rest // N, rest % N
        times = start[:, None] * L + torch.arange(L, device=chunks.device)[None, :]  # (M, L)
        w = world[:, None]
        first = data["first"][times, w]
        own = data["obs"][times, w, agent[:, None]]  # (M, L, D)
        if self.config.critic_input == "local":
            everyone = own[:, :, None, :]
        else:
            everyone = data["obs"][times[:, :, None], w[:, :, None], own_first_order(N).to(chunks.device)[agent][:, None, :]]
        t0 = start * L
        mu, _ = self.actor.sequence(own, data["actor_h"][t0, world, agent], first)
        values, _ = self.critic.sequence(everyone.flatten(-2), data["critic_h"][t0, world, agent], first)
        picked = {
            name: data[name][times, w, agent[:, None]]
            for name in ("u", "log_prob", "advantages", "norm_returns", "norm_old_values", "alive")
        }
        return {"mu": mu, "values": values, **picked}

    def _update(self, buf: dict[str, np.ndarray], lr_fraction: float) -> dict[str, float]:
        cfg = self.config
        data = self._chunk_tensors(buf)
        for opt, lr in ((self.actor_opt, cfg.ppo.actor_lr), (self.critic_opt, cfg.ppo.critic_lr)):
            for group in opt.param_groups:
                group["lr"] = lr * lr_fraction
        T = buf["rewards"].shape[0]
        n_chunks = (T // cfg.chunk_length) * cfg.n_worlds * self.n_agents
        mb_chunks = min(n_chunks, max(1, cfg.ppo.minibatch_size // cfg.chunk_length))
        stats = {"policy_loss": 0.0, "value_loss": 0.0, "entropy": 0.0, "approx_kl": 0.0, "clip_fraction": 0.0}
        count = 0
        for _ in range(cfg.ppo.ppo_epochs):
            perm = torch.randperm(n_chunks, generator=self.action_rng).to(self.device)
            for begin in range(0, n_chunks - mb_chunks + 1, mb_chunks):
                out = self._chunk_forward(data, perm[begin : begin + mb_chunks])
                std = self.actor.std()
                log_prob = self.actor.log_prob(out["u"], out["mu"], std)
                policy_loss, ratio, log_ratio = ppo_policy_loss(
                    log_prob, out["log_prob"], out["advantages"], cfg.ppo.clip_ratio, out["alive"]
                )
                entropy = gaussian_entropy(std)
                value_loss = clipped_value_loss(
                    out["values"], out["norm_old_values"], out["norm_returns"], cfg.ppo.value_clip, cfg.ppo.huber_delta,
                    out["alive"],
                )  # fmt: skip
                ppo_step(self, policy_loss, entropy, value_loss, ratio, log_ratio, stats)
                count += 1
        stats = {k: v / max(count, 1) for k, v in stats.items()}
        stats["action_std"] = float(self.actor.std().mean().detach())
        return stats

    # -- the loop ------------------------------------------------------------------------------
    def iterate(self) -> tuple[int, dict[str, float]]:
        if self.world is None:
            self._open_stage(self.progress.stage)
        buf = self._rollout()
        stats = self._update(buf, scheduled_lr_fraction(self.config.ppo.lr_schedule, self.progress, self.curriculum))
        return buf["rewards"].shape[0] * self.config.n_worlds, stats

    # -- checkpoints ---------------------------------------------------------------------------
    def save_checkpoint(self, path: Path | None = None) -> Path:
        path = path or self.out_dir / "checkpoint.pt"
        payload = {
            **common_checkpoint(self),
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "value_norm": self.value_norm.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "memory": {"actor_h": self.actor_h.cpu(), "critic_h": self.critic_h.cpu(), "first": self.first.copy()},
        }
        save_atomic(payload, path)
        return path

    @classmethod
    def resume(cls, out_dir: str | Path, **overrides) -> RMAPPOTrainer:
        """Continue the run in ``out_dir`` from its checkpoint, exactly where it stopped."""
        ckpt = load_run_file(Path(out_dir) / "checkpoint.pt", kind=RECURRENT_TRAINING_KIND)
        if ckpt["algo"] != "rmappo":
            raise SwarmnavError(f"{out_dir}: holds a {ckpt['algo']} run, not rmappo")
        config = replace(RMAPPOConfig.from_dict(ckpt["config"]), **overrides)
        trainer = cls(config, curriculum_of(ckpt), ckpt["seed"], out_dir, n_uavs=ckpt["n_uavs"], placement=placement_of(ckpt))
        trainer.actor.load_state_dict(ckpt["actor"])
        trainer.critic.load_state_dict(ckpt["critic"])
        trainer.value_norm.load_state_dict(ckpt["value_norm"])
        trainer.actor_opt.load_state_dict(ckpt["actor_opt"])
        trainer.critic_opt.load_state_dict(ckpt["critic_opt"])
        restore_common(trainer, ckpt)
        if trainer.world is not None:
            memory = ckpt["memory"]
            trainer.actor_h = memory["actor_h"].to(trainer.device)
            trainer.critic_h = memory["critic_h"].to(trainer.device)
            trainer.first = np.array(memory["first"], np.float32)
        return trainer
