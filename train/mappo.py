"""MAPPO with graph-attention actor and critic: EC-InforMAPPO and InforMAPPO (paper section 2.4).

Centralised training, decentralised execution: one actor shared by all agents acts on each
agent's own graph; the critic sees every agent's graph of the world. Reads top to bottom:
rollout -> GAE -> PPO epochs, repeated over the curriculum's stages. A checkpoint holds
everything (networks, optimisers, value normaliser, the worlds mid-episode, every RNG), so
a resumed run continues exactly where it stopped.
"""

from __future__ import annotations

import csv
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch import nn

from swarmnav.runtime.graph import GRAPH_SCHEMA_VERSION, NeighbourGraph
from swarmnav.sim_hil.metrics import EpisodeResult, summarise
from swarmnav.sim_hil.scenario import EVALUATION_SEED_START, WorldConfig, scenario_config
from swarmnav.sim_hil.world import BatchedWorld
from swarmnav.train.checkpoint import actor_payload, load_checkpoint, save_atomic
from swarmnav.train.config import Curriculum, MAPPOConfig
from swarmnav.train.networks import GraphActor, GraphCritic, squashed_gaussian_log_prob


class ValueNorm(nn.Module):
    """Running mean/std of value targets, debiased EMA as in MAPPO's ValueNorm (beta 0.99999)."""

    def __init__(self, beta: float = 0.99999, epsilon: float = 1e-5):
        super().__init__()
        self.beta, self.epsilon = beta, epsilon
        self.register_buffer("mean", torch.zeros(()))
        self.register_buffer("mean_sq", torch.zeros(()))
        self.register_buffer("debias", torch.zeros(()))

    def update(self, x: torch.Tensor) -> None:
        self.mean.mul_(self.beta).add_(x.mean() * (1 - self.beta))
        self.mean_sq.mul_(self.beta).add_((x * x).mean() * (1 - self.beta))
        self.debias.mul_(self.beta).add_(1 - self.beta)

    def _stats(self) -> tuple[torch.Tensor, torch.Tensor]:
        d = self.debias.clamp(min=self.epsilon)
        mean = self.mean / d
        var = (self.mean_sq / d - mean * mean).clamp(min=1e-2)
        return mean, var.sqrt()

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        mean, std = self._stats()
        return (x - mean) / std

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        mean, std = self._stats()
        return x * std + mean


def compute_gae(
    rewards: np.ndarray, values: np.ndarray, dones: np.ndarray, gamma: float, lam: float
) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimation.

    rewards (T, ...), values (T + 1, ...) with values[T] the bootstrap, dones (T, ...) True where
    the episode ended at step t (values[t + 1] then belongs to the next episode and is not used).
    Returns (advantages, returns), both (T, ...).
    """
    T = rewards.shape[0]
    advantages = np.zeros_like(rewards)
    last = np.zeros_like(rewards[0])
    for t in reversed(range(T)):
        not_done = 1.0 - dones[t]
        delta = rewards[t] + gamma * values[t + 1] * not_done - values[t]
        last = delta + gamma * lam * not_done * last
        advantages[t] = last
    return advantages, advantages + values[:T]


def ppo_policy_loss(
    log_prob: torch.Tensor, old_log_prob: torch.Tensor, advantages: torch.Tensor, clip_ratio: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """PPO's clipped surrogate loss; returns (loss, ratio, log_ratio) for the statistics."""
    log_ratio = log_prob - old_log_prob
    ratio = log_ratio.exp()
    loss = -torch.min(ratio * advantages, ratio.clamp(1 - clip_ratio, 1 + clip_ratio) * advantages).mean()
    return loss, ratio, log_ratio


def clipped_value_loss(
    values: torch.Tensor, old_values: torch.Tensor, targets: torch.Tensor, value_clip: float, huber_delta: float
) -> torch.Tensor:
    """MAPPO's value loss: the larger of the Huber losses of the value and of its clipped change (normalised units)."""
    clipped = old_values + (values - old_values).clamp(-value_clip, value_clip)
    huber = nn.functional.huber_loss
    return torch.max(
        huber(values, targets, reduction="none", delta=huber_delta),
        huber(clipped, targets, reduction="none", delta=huber_delta),
    ).mean()


def gaussian_entropy(std: torch.Tensor) -> torch.Tensor:
    """Entropy of the diagonal Gaussian over u (before the tanh), summed over action dimensions."""
    return (torch.log(std) + 0.5 * math.log(2 * math.pi * math.e)).sum()


@dataclass
class Progress:
    env_steps: int = 0  # over the whole curriculum
    stage: int = 0
    stage_env_steps: int = 0
    updates: int = 0


def scheduled_lr_fraction(schedule: str, progress: Progress, curriculum: Curriculum) -> float:
    """The learning-rate multiplier of MAPPOConfig.lr_schedule at this point of the run."""
    if schedule == "stage":
        return max(0.05, 1.0 - progress.stage_env_steps / curriculum.stages[progress.stage].env_steps)
    if schedule == "curriculum":
        return max(0.05, 1.0 - progress.env_steps / curriculum.total_env_steps)
    return 1.0


def torch_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


class MAPPOTrainer:
    """Trains one actor (and critic) over a curriculum; ``out_dir`` holds logs and checkpoints."""

    def __init__(
        self,
        config: MAPPOConfig,
        curriculum: Curriculum,
        seed: int,
        out_dir: str | Path,
        *,
        n_uavs: int | None = None,
        checkpoint_every_updates: int = 10,
    ) -> None:
        self.config = config
        self.curriculum = curriculum
        self.seed = seed
        self.out_dir = Path(out_dir)
        self.n_uavs = n_uavs
        self.checkpoint_every_updates = checkpoint_every_updates
        torch.set_num_threads(config.torch_threads)
        torch.manual_seed(seed)
        self.device = torch_device(config.device)
        heads = config.attention_heads
        self.actor = GraphActor(config.hidden_dim, config.gnn_layers, config.tied_edge, heads=heads).to(self.device)
        self.critic = GraphCritic(config.hidden_dim, config.gnn_layers, config.tied_edge, heads=heads).to(self.device)
        self.value_norm = ValueNorm().to(self.device)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr, eps=1e-5)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=config.critic_lr, eps=1e-5)
        self.progress = Progress()
        self.seed_rng = np.random.default_rng(seed)
        self.action_rng = torch.Generator().manual_seed(seed + 1)
        self.world: BatchedWorld | None = None
        self.graph: NeighbourGraph | None = None
        self.recent: list[EpisodeResult] = []

    # -- worlds ---------------------------------------------------------------------------------
    def world_config(self, stage: int) -> WorldConfig:
        return scenario_config(self.curriculum.stages[stage].scenario, uavs=self.n_uavs)

    def _training_seed(self, _world: int) -> int:
        return int(self.seed_rng.integers(0, EVALUATION_SEED_START))

    def _open_stage(self, stage: int) -> None:
        if self.world is not None:
            self.world.close()
        self.world = BatchedWorld(
            self.world_config(stage), self.config.n_worlds, k=self.config.k, seed_source=self._training_seed
        )
        self.graph = self.world.reset([self._training_seed(w) for w in range(self.config.n_worlds)])

    def _tensors(self, graph: NeighbourGraph) -> tuple[torch.Tensor, ...]:
        x = graph.as_inputs()
        return tuple(
            torch.from_numpy(x[name]).to(self.device) for name in ("self_features", "node_features", "edge_features", "mask")
        )

    # -- one update ----------------------------------------------------------------------------
    def _rollout(self) -> dict[str, np.ndarray]:
        cfg, world = self.config, self.world
        assert world is not None and self.graph is not None
        T, B, N, K = cfg.rollout_steps(world.config.n_uavs), world.n_worlds, world.config.n_uavs, cfg.k
        buf = {
            "self_features": np.zeros((T, B * N, 6), np.float32),
            "node_features": np.zeros((T, B * N, K, 14), np.float32),
            "edge_features": np.zeros((T, B * N, K, 7), np.float32),
            "mask": np.zeros((T, B * N, K), bool),
            "u": np.zeros((T, B * N, 3), np.float32),
            "log_prob": np.zeros((T, B * N), np.float32),
            "values": np.zeros((T + 1, B * N), np.float32),
            "rewards": np.zeros((T, B * N), np.float32),
            "dones": np.zeros((T, B * N), np.float32),
        }
        graph = self.graph
        with torch.no_grad():
            for t in range(T):
                inputs = graph.as_inputs()
                for name in ("self_features", "node_features", "edge_features", "mask"):
                    buf[name][t] = inputs[name]
                obs = self._tensors(graph)
                mu = self.actor(*obs)
                std = self.actor.std()
                noise = torch.randn(mu.shape, generator=self.action_rng).to(self.device)
                u = mu + std * noise
                buf["u"][t] = u.cpu().numpy()
                buf["log_prob"][t] = squashed_gaussian_log_prob(u, mu, std).cpu().numpy()
                buf["values"][t] = self.value_norm.denormalize(self.critic(*obs, n_agents=N)).cpu().numpy()
                step = world.step(torch.tanh(u).cpu().numpy().reshape(B, N, 3))
                buf["rewards"][t] = step.rewards.reshape(-1)
                buf["dones"][t] = np.repeat(step.done, N)
                self.recent.extend(r for _, r in step.finished)
                graph = step.graph
            buf["values"][T] = self.value_norm.denormalize(self.critic(*self._tensors(graph), n_agents=N)).cpu().numpy()
        self.graph = graph
        adv, ret = compute_gae(buf["rewards"], buf["values"], buf["dones"], cfg.gamma, cfg.gae_lambda)
        buf["advantages"], buf["returns"] = adv, ret
        return buf

    def _update(self, buf: dict[str, np.ndarray], lr_fraction: float) -> dict[str, float]:
        cfg = self.config
        N = self.world.config.n_uavs
        T, BN = buf["rewards"].shape
        n_steps = T * (BN // N)  # env steps in the buffer; a minibatch takes whole env steps
        dev = self.device

        def env_step_view(name: str) -> torch.Tensor:
            x = torch.from_numpy(buf[name])
            return x.reshape((n_steps, N) + x.shape[2:]).to(dev)

        data = {name: env_step_view(name) for name in buf if name not in ("values", "rewards", "dones")}
        data["old_values"] = torch.from_numpy(buf["values"][:T]).reshape(n_steps, N).to(dev)
        returns = data["returns"]
        self.value_norm.update(returns)
        data["norm_returns"] = self.value_norm.normalize(returns)
        data["norm_old_values"] = self.value_norm.normalize(data["old_values"])
        adv = data["advantages"]
        if cfg.advantage_norm:
            data["advantages"] = (adv - adv.mean()) / (adv.std() + 1e-8)
        for opt, lr in ((self.actor_opt, cfg.actor_lr), (self.critic_opt, cfg.critic_lr)):
            for group in opt.param_groups:
                group["lr"] = lr * lr_fraction

        mb_steps = max(1, cfg.minibatch_size // N)
        stats = {"policy_loss": 0.0, "value_loss": 0.0, "entropy": 0.0, "approx_kl": 0.0, "clip_fraction": 0.0}
        count = 0
        for _ in range(cfg.ppo_epochs):
            perm = torch.randperm(n_steps, generator=self.action_rng).to(dev)
            for start in range(0, n_steps - mb_steps + 1, mb_steps):
                idx = perm[start : start + mb_steps]

                def flat(name: str, idx: torch.Tensor = idx) -> torch.Tensor:
                    x = data[name][idx]
                    return x.reshape((-1,) + x.shape[2:])

                obs = tuple(flat(n) for n in ("self_features", "node_features", "edge_features", "mask"))
                mu = self.actor(*obs)
                std = self.actor.std()
                log_prob = squashed_gaussian_log_prob(flat("u"), mu, std)
                policy_loss, ratio, log_ratio = ppo_policy_loss(log_prob, flat("log_prob"), flat("advantages"), cfg.clip_ratio)
                entropy = gaussian_entropy(std)

                values = self.critic(*obs, n_agents=N)
                value_loss = clipped_value_loss(
                    values, flat("norm_old_values"), flat("norm_returns"), cfg.value_clip, cfg.huber_delta
                )

                loss = policy_loss - cfg.entropy_coef * entropy + cfg.value_loss_coef * value_loss
                self.actor_opt.zero_grad(set_to_none=True)
                self.critic_opt.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(self.actor.parameters(), cfg.max_grad_norm)
                nn.utils.clip_grad_norm_(self.critic.parameters(), cfg.max_grad_norm)
                self.actor_opt.step()
                self.critic_opt.step()

                with torch.no_grad():
                    stats["policy_loss"] += float(policy_loss)
                    stats["value_loss"] += float(value_loss)
                    stats["entropy"] += float(entropy)
                    stats["approx_kl"] += float(((ratio - 1) - log_ratio).mean())
                    stats["clip_fraction"] += float(((ratio - 1).abs() > cfg.clip_ratio).float().mean())
                count += 1
        return {k: v / max(count, 1) for k, v in stats.items()}

    # -- the loop ------------------------------------------------------------------------------
    def train(self, max_env_steps: int | None = None, progress_bar: bool = True) -> Path:
        """Train until the curriculum ends (or until ``max_env_steps`` in total); returns the actor path."""
        self.out_dir.mkdir(parents=True, exist_ok=True)
        stop_at = self.curriculum.total_env_steps if max_env_steps is None else max_env_steps
        log_path = self.out_dir / "progress.csv"
        writer = open_tensorboard(self.out_dir)
        bar = None
        if progress_bar:
            from tqdm import tqdm

            bar = tqdm(total=stop_at, initial=self.progress.env_steps, unit="step", dynamic_ncols=True)
        try:
            while self.progress.env_steps < stop_at and self.progress.stage < len(self.curriculum.stages):
                stage = self.curriculum.stages[self.progress.stage]
                if self.world is None:
                    self._open_stage(self.progress.stage)
                t0 = time.perf_counter()
                buf = self._rollout()
                env_steps = buf["rewards"].shape[0] * self.world.n_worlds
                stats = self._update(buf, scheduled_lr_fraction(self.config.lr_schedule, self.progress, self.curriculum))
                elapsed = time.perf_counter() - t0
                self.progress.env_steps += env_steps
                self.progress.stage_env_steps += env_steps
                self.progress.updates += 1
                row = self._log_row(stage.scenario, stats, env_steps / elapsed)
                append_csv_row(log_path, row)
                if writer is not None:
                    for key, value in row.items():
                        if isinstance(value, (int, float)) and key != "env_steps":
                            writer.add_scalar(key, value, row["env_steps"])
                if bar is not None:
                    bar.update(env_steps)
                    bar.set_postfix(
                        stage=stage.scenario, sps=f"{row['env_steps_per_s']:.0f}",
                        ret=f"{row['mean_return']:.1f}", succ=f"{row['success_rate']:.1f}%",
                    )  # fmt: skip
                if self.progress.stage_env_steps >= stage.env_steps:
                    self._save_actor(self.out_dir / f"actor_stage{self.progress.stage}_{stage.scenario}.pt")
                    self.progress.stage += 1
                    self.progress.stage_env_steps = 0
                    if self.world is not None:
                        self.world.close()
                    self.world, self.graph = None, None
                    self.save_checkpoint()
                elif self.progress.updates % self.checkpoint_every_updates == 0:
                    self.save_checkpoint()
            self.save_checkpoint()
            return self._save_actor(self.out_dir / "actor.pt")
        finally:
            if bar is not None:
                bar.close()
            if writer is not None:
                writer.close()

    def _log_row(self, scenario: str, stats: dict, env_steps_per_s: float) -> dict:
        recent, self.recent = self.recent, []
        metrics = summarise(recent) if recent else {}
        return {
            "env_steps": self.progress.env_steps,
            "stage": self.progress.stage,
            "scenario": scenario,
            "episodes": len(recent),
            "mean_return": metrics.get("average_return", float("nan")),
            "success_rate": metrics.get("success_rate", float("nan")),
            "collision_rate": metrics.get("collision_rate", float("nan")),
            "env_steps_per_s": env_steps_per_s,
            **stats,
            "action_std": float(self.actor.std().mean().detach()),
        }

    # -- checkpoints ---------------------------------------------------------------------------
    def _save_actor(self, path: Path) -> Path:
        stage = min(self.progress.stage, len(self.curriculum.stages) - 1)
        save_atomic(
            actor_payload(
                self.actor, self.config, self.world_config(stage), trained_env_steps=self.progress.env_steps,
                curriculum=self.curriculum.name, seed=self.seed,
            ),
            path,
        )  # fmt: skip
        return path

    def save_checkpoint(self, path: Path | None = None) -> Path:
        path = path or self.out_dir / "checkpoint.pt"
        payload = {
            "kind": "swarmnav.training_checkpoint",
            "schema": GRAPH_SCHEMA_VERSION,
            "config": self.config.to_dict(),
            "curriculum": [(s.scenario, s.env_steps) for s in self.curriculum.stages],
            "curriculum_name": self.curriculum.name,
            "seed": self.seed,
            "n_uavs": self.n_uavs,
            "progress": vars(self.progress).copy(),
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "value_norm": self.value_norm.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "seed_rng": self.seed_rng.bit_generator.state,
            "action_rng": self.action_rng.get_state(),
            "torch_rng": torch.get_rng_state(),
            "world": None if self.world is None else self.world.state_dict(),
        }
        save_atomic(payload, path)
        return path

    @classmethod
    def resume(cls, out_dir: str | Path, **overrides) -> MAPPOTrainer:
        """Continue the run in ``out_dir`` from its checkpoint, exactly where it stopped."""
        ckpt = load_checkpoint(Path(out_dir) / "checkpoint.pt", kind="swarmnav.training_checkpoint")
        config = replace(MAPPOConfig.from_dict(ckpt["config"]), **overrides)
        from swarmnav.train.config import Stage

        curriculum = Curriculum(ckpt["curriculum_name"], tuple(Stage(s, n) for s, n in ckpt["curriculum"]))
        trainer = cls(config, curriculum, ckpt["seed"], out_dir, n_uavs=ckpt["n_uavs"])
        trainer.actor.load_state_dict(ckpt["actor"])
        trainer.critic.load_state_dict(ckpt["critic"])
        trainer.value_norm.load_state_dict(ckpt["value_norm"])
        trainer.actor_opt.load_state_dict(ckpt["actor_opt"])
        trainer.critic_opt.load_state_dict(ckpt["critic_opt"])
        trainer.progress = Progress(**ckpt["progress"])
        trainer.seed_rng.bit_generator.state = ckpt["seed_rng"]
        trainer.action_rng.set_state(ckpt["action_rng"])
        torch.set_rng_state(ckpt["torch_rng"])
        if ckpt["world"] is not None and trainer.progress.stage < len(curriculum.stages):
            trainer.world = BatchedWorld(
                trainer.world_config(trainer.progress.stage), config.n_worlds, k=config.k,
                seed_source=trainer._training_seed,
            )  # fmt: skip
            trainer.world.load_state_dict(ckpt["world"])
            trainer.graph = trainer.world.observe()
        return trainer

    def close(self) -> None:
        if self.world is not None:
            self.world.close()


def append_csv_row(path: Path, row: dict) -> None:
    new = not path.exists()
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(row))
        if new:
            writer.writeheader()
        writer.writerow(row)


def open_tensorboard(out_dir: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is optional; the CSV log always exists
        return None
    return SummaryWriter(str(out_dir / "tb"))
