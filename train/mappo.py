"""MAPPO with graph-attention actor and critic: EC-InforMAPPO and InforMAPPO (paper section 2.4).

Centralised training, decentralised execution: one actor shared by all agents acts on each
agent's own graph; the critic sees every agent's graph of the world. Reads top to bottom:
rollout -> GAE -> PPO epochs, repeated over the curriculum's stages. A checkpoint holds
everything (networks, optimisers, value normaliser, the worlds mid-episode, every RNG), so
a resumed run continues exactly where it stopped.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from torch import nn

from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.graph import SELF_DIM, NeighbourGraph
from swarmnav.sim_hil.scenario import DEFAULT_PLACEMENT
from swarmnav.train.checkpoint import actor_payload, load_checkpoint, save_atomic
from swarmnav.train.config import Curriculum, MAPPOConfig
from swarmnav.train.networks import INIT_LOG_STD, GraphActor, GraphCritic, squashed_gaussian_log_prob
from swarmnav.train.parallel_update import CRITIC_INPUTS, CriticProcess
from swarmnav.train.runner import (
    CurriculumTrainerBase,
    Progress,
    common_checkpoint,
    curriculum_of,
    placement_of,
    restore_common,
)

TRAINING_KIND = "swarmnav.training_checkpoint"
# The buffer entries that minibatch_losses takes, in its argument order.
# "alive" is 1 where the agent was flying when it acted, 0 for a crashed one (death masking, as MAPPO's reference
# masks dead agents): a crashed agent's steps count in neither loss nor the advantages' normalisation.
MINIBATCH_INPUTS = ("self_features", "node_features", "edge_features", "mask", "u", "log_prob", "advantages",
                    "alive", "norm_old_values", "norm_returns")  # fmt: skip
# Those of the actor's half alone (actor_losses), when the critic's half runs in another process (update_procs 2).
ACTOR_INPUTS = MINIBATCH_INPUTS[:8]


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
    the episode ended at step t, or the agent crashed at it (values[t + 1] is then not used: nothing is
    bootstrapped past a crash).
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


def masked_mean(x: torch.Tensor, weights: torch.Tensor | None) -> torch.Tensor:
    """The mean of x over the entries whose weight is 1 (all of them without weights)."""
    if weights is None:
        return x.mean()
    return (x * weights).sum() / weights.sum().clamp(min=1.0)


def ppo_policy_loss(
    log_prob: torch.Tensor, old_log_prob: torch.Tensor, advantages: torch.Tensor, clip_ratio: float,
    alive: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:  # fmt: skip
    """PPO's clipped surrogate loss (over the alive agents' steps); returns (loss, ratio, log_ratio)."""
    log_ratio = log_prob - old_log_prob
    ratio = log_ratio.exp()
    surrogate = torch.min(ratio * advantages, ratio.clamp(1 - clip_ratio, 1 + clip_ratio) * advantages)
    return -masked_mean(surrogate, alive), ratio, log_ratio


def clipped_value_loss(
    values: torch.Tensor, old_values: torch.Tensor, targets: torch.Tensor, value_clip: float, huber_delta: float,
    alive: torch.Tensor | None = None,
) -> torch.Tensor:  # fmt: skip
    """MAPPO's value loss: the larger of the Huber losses of the value and of its clipped change (normalised units),
    over the alive agents' steps."""
    clipped = old_values + (values - old_values).clamp(-value_clip, value_clip)
    huber = nn.functional.huber_loss
    loss = torch.max(
        huber(values, targets, reduction="none", delta=huber_delta),
        huber(clipped, targets, reduction="none", delta=huber_delta),
    )
    return masked_mean(loss, alive)


def ppo_step(trainer, policy_loss, entropy, value_loss, ratio, log_ratio, stats: dict[str, float]) -> None:
    """One gradient step of a PPO trainer (its actor, critic and their optimisers) on the joint loss,
    each network's gradient clipped to max_grad_norm, and the minibatch's statistics added to ``stats``."""
    cfg = trainer.config
    loss = policy_loss - cfg.ppo.entropy_coef * entropy + cfg.ppo.value_loss_coef * value_loss
    trainer.actor_opt.zero_grad(set_to_none=True)
    trainer.critic_opt.zero_grad(set_to_none=True)
    loss.backward()
    nn.utils.clip_grad_norm_(trainer.actor.parameters(), cfg.ppo.max_grad_norm)
    nn.utils.clip_grad_norm_(trainer.critic.parameters(), cfg.ppo.max_grad_norm)
    trainer.actor_opt.step()
    trainer.critic_opt.step()
    add_policy_statistics(stats, policy_loss, entropy, ratio, log_ratio, cfg.ppo.clip_ratio)
    stats["value_loss"] += float(value_loss.detach())


def actor_step(trainer, policy_loss, entropy, ratio, log_ratio, stats: dict[str, float]) -> None:
    """ppo_step's actor half alone (the critic's runs in a CriticProcess): the same gradient for the actor, since
    the value loss does not depend on the actor's parameters."""
    cfg = trainer.config
    trainer.actor_opt.zero_grad(set_to_none=True)
    (policy_loss - cfg.ppo.entropy_coef * entropy).backward()
    nn.utils.clip_grad_norm_(trainer.actor.parameters(), cfg.ppo.max_grad_norm)
    trainer.actor_opt.step()
    add_policy_statistics(stats, policy_loss, entropy, ratio, log_ratio, cfg.ppo.clip_ratio)


def add_policy_statistics(stats: dict[str, float], policy_loss, entropy, ratio, log_ratio, clip_ratio: float) -> None:
    with torch.no_grad():
        stats["policy_loss"] += float(policy_loss)
        stats["entropy"] += float(entropy)
        stats["approx_kl"] += float(((ratio - 1) - log_ratio).mean())
        stats["clip_fraction"] += float(((ratio - 1).abs() > clip_ratio).float().mean())


def gaussian_entropy(std: torch.Tensor) -> torch.Tensor:
    """Entropy of the diagonal Gaussian over u (before the tanh), summed over action dimensions."""
    return (torch.log(std) + 0.5 * math.log(2 * math.pi * math.e)).sum()


def actor_losses(actor: GraphActor, cfg: MAPPOConfig, self_features, node_features, edge_features, mask, u,
                 old_log_prob, advantages, alive) -> tuple[torch.Tensor, ...]:  # fmt: skip
    """The actor's part of PPO's losses on a minibatch: (policy loss, entropy, ratio, log ratio)."""
    mu = actor(self_features, node_features, edge_features, mask)
    std = actor.std()
    log_prob = squashed_gaussian_log_prob(u, mu, std)
    policy_loss, ratio, log_ratio = ppo_policy_loss(log_prob, old_log_prob, advantages, cfg.ppo.clip_ratio, alive)
    return policy_loss, gaussian_entropy(std), ratio, log_ratio


def critic_loss(critic: GraphCritic, cfg: MAPPOConfig, self_features, node_features, edge_features, mask, old_values,
               returns, alive, n_agents: int) -> torch.Tensor:  # fmt: skip
    """The critic's part: the clipped value loss on a minibatch of whole env steps (values, returns normalised)."""
    values = critic(self_features, node_features, edge_features, mask, n_agents=n_agents)
    return clipped_value_loss(values, old_values, returns, cfg.ppo.value_clip, cfg.ppo.huber_delta, alive)


def minibatch_losses(actor: GraphActor, critic: GraphCritic, cfg: MAPPOConfig, self_features, node_features,
                     edge_features, mask, u, old_log_prob, advantages, alive, old_values, returns,
                     n_agents: int) -> tuple[torch.Tensor, ...]:  # fmt: skip
    """PPO's losses on one minibatch of whole env steps (agents of a world adjacent; values and returns
    normalised; alive 1 for a flying agent's step, 0 for a crashed one's): (policy loss, entropy, value loss,
    ratio, log ratio)."""
    obs = (self_features, node_features, edge_features, mask)
    policy_loss, entropy, ratio, log_ratio = actor_losses(actor, cfg, *obs, u, old_log_prob, advantages, alive)
    value_loss = critic_loss(critic, cfg, *obs, old_values, returns, alive, n_agents)
    return policy_loss, entropy, value_loss, ratio, log_ratio


def _maybe_compiled(fn: Callable, cfg: MAPPOConfig) -> Callable:
    """``fn`` compiled into a few fused kernels (and their backward) when ``cfg.compile``."""
    return torch.compile(fn, dynamic=False) if cfg.compile else fn


def losses_function(actor: GraphActor, critic: GraphCritic, cfg: MAPPOConfig) -> Callable[..., tuple[torch.Tensor, ...]]:
    def losses(*inputs: torch.Tensor, n_agents: int) -> tuple[torch.Tensor, ...]:
        return minibatch_losses(actor, critic, cfg, *inputs, n_agents=n_agents)

    return _maybe_compiled(losses, cfg)


def actor_losses_function(actor: GraphActor, cfg: MAPPOConfig) -> Callable[..., tuple[torch.Tensor, ...]]:
    def losses(*inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return actor_losses(actor, cfg, *inputs)

    return _maybe_compiled(losses, cfg)


def critic_loss_function(critic: GraphCritic, cfg: MAPPOConfig) -> Callable[..., torch.Tensor]:
    """critic_loss on this critic (compiled when asked); module-level, so the CriticProcess builds it the same way."""

    def loss(*inputs: torch.Tensor, n_agents: int) -> torch.Tensor:
        return critic_loss(critic, cfg, *inputs, n_agents=n_agents)

    return _maybe_compiled(loss, cfg)


def policy_and_value_function(
    actor: GraphActor, critic: GraphCritic, cfg: MAPPOConfig
) -> Callable[..., tuple[torch.Tensor, ...]]:
    """The rollout's forward pass: (the actor's mean, its std, the critic's normalised value); compiled when
    ``cfg.compile`` (about half the eager time on a batch of 64 hard worlds)."""

    def forward(*obs: torch.Tensor, n_agents: int) -> tuple[torch.Tensor, ...]:
        return actor(*obs), actor.std(), critic(*obs, n_agents=n_agents)

    return _maybe_compiled(forward, cfg)


def scheduled_lr_fraction(schedule: str, progress: Progress, curriculum: Curriculum) -> float:
    """The learning-rate multiplier of PPOConfig.lr_schedule at this point of the run."""
    if schedule == "stage":
        return max(0.05, 1.0 - progress.stage_env_steps / curriculum.stages[progress.stage].env_steps)
    if schedule == "curriculum":
        return max(0.05, 1.0 - progress.env_steps / curriculum.total_env_steps)
    return 1.0


class MAPPOTrainer(CurriculumTrainerBase):
    """Trains one actor (and critic) over a curriculum; ``out_dir`` holds logs and checkpoints."""

    def __init__(
        self,
        config: MAPPOConfig,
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
        heads = config.attention_heads
        log_std = INIT_LOG_STD if config.init_log_std is None else config.init_log_std
        self.actor = GraphActor(config.hidden_dim, config.gnn_layers, config.tied_edge, heads=heads, init_log_std=log_std).to(
            self.device
        )
        self.critic = GraphCritic(config.hidden_dim, config.gnn_layers, config.tied_edge, heads=heads)
        self.critic.to(self.device)
        self.value_norm = ValueNorm().to(self.device)
        fused = True if config.compile else None  # the fused Adam kernel, one op per step instead of one per tensor
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=config.ppo.actor_lr, eps=1e-5, fused=fused)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=config.ppo.critic_lr, eps=1e-5, fused=fused)
        # The minibatch's forward pass and losses, compiled into a few fused kernels (and their backward) when asked.
        self._losses = losses_function(self.actor, self.critic, config)
        self._policy_and_value = policy_and_value_function(self.actor, self.critic, config)
        # update_procs 2: the critic's half of every update runs in a worker process (started at the first update).
        self._critic_proc: CriticProcess | None = None
        if config.update_procs > 1:
            if self.device.type != "cpu":
                raise SwarmnavError(f"update_procs={config.update_procs} runs the critic's update in a second CPU "
                                    f"process; on {self.device.type} use 1")  # fmt: skip
            self._actor_losses = actor_losses_function(self.actor, config)

    @property
    def rollout_procs(self) -> int:
        return self.config.rollout_procs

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
            "self_features": np.zeros((T, B * N, SELF_DIM), np.float32),
            "node_features": np.zeros((T, B * N, K, 14), np.float32),
            "edge_features": np.zeros((T, B * N, K, 7), np.float32),
            "mask": np.zeros((T, B * N, K), bool),
            "u": np.zeros((T, B * N, 3), np.float32),
            "log_prob": np.zeros((T, B * N), np.float32),
            "values": np.zeros((T + 1, B * N), np.float32),
            "rewards": np.zeros((T, B * N), np.float32),
            "dones": np.zeros((T, B * N), np.float32),
            "alive": np.zeros((T, B * N), np.float32),
        }
        graph = self.graph
        alive = world.alive.reshape(-1)
        with torch.no_grad():
            for t in range(T):
                buf["alive"][t] = alive
                inputs = graph.as_inputs()
                for name in ("self_features", "node_features", "edge_features", "mask"):
                    buf[name][t] = inputs[name]
                mu, std, value = self._policy_and_value(*self._tensors(graph), n_agents=N)
                noise = torch.randn(mu.shape, generator=self.action_rng).to(self.device)
                u = mu + std * noise
                buf["u"][t] = u.cpu().numpy()
                buf["log_prob"][t] = squashed_gaussian_log_prob(u, mu, std).cpu().numpy()
                buf["values"][t] = self.value_norm.denormalize(value).cpu().numpy()
                step = world.step(torch.tanh(u).cpu().numpy().reshape(B, N, 3))
                buf["rewards"][t] = step.rewards.reshape(-1)
                alive = step.alive.reshape(-1)
                # an agent's trajectory ends with its episode or at its crash: no bootstrap past either
                buf["dones"][t] = np.repeat(step.done, N) | (buf["alive"][t] > 0) & ~alive
                self.recent.extend(r for _, r in step.finished)
                self.seeds.record(r for _, r in step.finished)
                graph = step.graph
            value = self._policy_and_value(*self._tensors(graph), n_agents=N)[2]
            buf["values"][T] = self.value_norm.denormalize(value).cpu().numpy()
        self.graph = graph
        adv, ret = compute_gae(buf["rewards"], buf["values"], buf["dones"], cfg.ppo.gamma, cfg.ppo.gae_lambda)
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
        flying = data["alive"] > 0  # death masking: a crashed agent's steps inform neither the statistics nor the losses
        self.value_norm.update(returns[flying] if flying.any() else returns)
        data["norm_returns"] = self.value_norm.normalize(returns)
        data["norm_old_values"] = self.value_norm.normalize(data["old_values"])
        adv = data["advantages"]
        if cfg.ppo.advantage_norm:
            live = adv[flying] if flying.sum() > 1 else adv
            data["advantages"] = (adv - live.mean()) / (live.std() + 1e-8)
        for opt, lr in ((self.actor_opt, cfg.ppo.actor_lr), (self.critic_opt, cfg.ppo.critic_lr)):
            for group in opt.param_groups:
                group["lr"] = lr * lr_fraction

        mb_steps = max(1, cfg.ppo.minibatch_size // N)
        # every epoch's minibatch order, drawn up front (the same draws, in the same order, as one per epoch)
        perms = [torch.randperm(n_steps, generator=self.action_rng).to(dev) for _ in range(cfg.ppo.ppo_epochs)]
        minibatches = [perm[s : s + mb_steps] for perm in perms for s in range(0, n_steps - mb_steps + 1, mb_steps)]

        def flat(name: str, idx: torch.Tensor) -> torch.Tensor:
            x = data[name][idx]
            return x.reshape((-1,) + x.shape[2:])

        stats = {"policy_loss": 0.0, "value_loss": 0.0, "entropy": 0.0, "approx_kl": 0.0, "clip_fraction": 0.0}
        count = len(minibatches)
        if cfg.update_procs == 1:
            for idx in minibatches:
                inputs = (flat(n, idx) for n in MINIBATCH_INPUTS)
                policy_loss, entropy, value_loss, ratio, log_ratio = self._losses(*inputs, n_agents=N)
                ppo_step(self, policy_loss, entropy, value_loss, ratio, log_ratio, stats)
        else:  # the critic's epochs in the worker process while the actor's run here
            if self._critic_proc is None:
                self._critic_proc = CriticProcess(cfg, self.critic, critic_loss_function)
            critic_data = {name: data[name] for name in CRITIC_INPUTS}
            self._critic_proc.start(critic_data, minibatches, N, cfg.ppo.critic_lr * lr_fraction, self.critic_opt.state_dict())
            for idx in minibatches:
                policy_loss, entropy, ratio, log_ratio = self._actor_losses(*(flat(n, idx) for n in ACTOR_INPUTS))
                actor_step(self, policy_loss, entropy, ratio, log_ratio, stats)
            mean_value_loss, critic_state = self._critic_proc.finish()
            self.critic_opt.load_state_dict(critic_state)  # kept here for the checkpoints
            stats["value_loss"] = mean_value_loss * count
        return {k: v / max(count, 1) for k, v in stats.items()}

    def minibatch_losses(self, *inputs: torch.Tensor, n_agents: int) -> tuple[torch.Tensor, ...]:
        """PPO's losses on one minibatch (MINIBATCH_INPUTS, in order), eager: the module-level minibatch_losses."""
        return minibatch_losses(self.actor, self.critic, self.config, *inputs, n_agents=n_agents)

    # -- the loop (CurriculumTrainerBase.train) ----------------------------------------------------
    def iterate(self) -> tuple[int, dict[str, float]]:
        """One rollout of every world and the PPO epochs on it: (env steps, statistics)."""
        if self.world is None:
            self._open_stage(self.progress.stage)
        buf = self._rollout()
        stats = self._update(buf, scheduled_lr_fraction(self.config.ppo.lr_schedule, self.progress, self.curriculum))
        stats["action_std"] = float(self.actor.std().mean().detach())
        return buf["rewards"].shape[0] * self.world.n_worlds, stats

    def close(self) -> None:
        super().close()
        if self._critic_proc is not None:
            self._critic_proc.close()
            self._critic_proc = None

    # -- fine-tuning ---------------------------------------------------------------------------
    def load_networks(self, path: str | Path) -> None:
        """Start from the actor, critic and value normaliser of another run's checkpoint (fine-tuning).

        The optimisers, progress and RNGs stay this run's own; the networks must have this run's shape.
        A set ``config.init_log_std`` replaces the loaded exploration std."""
        ckpt = load_checkpoint(path, kind=TRAINING_KIND)
        theirs = MAPPOConfig.from_dict(ckpt["config"])
        for name in ("algo", "hidden_dim", "gnn_layers", "attention_heads", "k"):
            if getattr(theirs, name) != getattr(self.config, name):
                raise SwarmnavError(
                    f"{path}: cannot fine-tune from it: its {name} is {getattr(theirs, name)!r}, this run's is "
                    f"{getattr(self.config, name)!r}"
                )
        for name in ("actor", "critic", "value_norm"):
            getattr(self, name).load_state_dict(ckpt[name])
        if self.config.init_log_std is not None:
            with torch.no_grad():
                self.actor.log_std.fill_(self.config.init_log_std)

    # -- checkpoints ---------------------------------------------------------------------------
    def save_actor(self, path: Path) -> Path:
        stage = min(self.progress.stage, len(self.curriculum.stages) - 1)
        save_atomic(
            actor_payload(
                self.actor, self.config, self.world_config(stage),
                trained_env_steps=self.config.init_env_steps + self.progress.env_steps,
                curriculum=self.curriculum.name, seed=self.seed,
            ),
            path,
        )  # fmt: skip
        return path

    def save_checkpoint(self, path: Path | None = None) -> Path:
        path = path or self.out_dir / "checkpoint.pt"
        payload = {
            **common_checkpoint(self, TRAINING_KIND),
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "value_norm": self.value_norm.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
        }
        save_atomic(payload, path)
        return path

    @classmethod
    def resume(cls, out_dir: str | Path, **overrides) -> MAPPOTrainer:
        """Continue the run in ``out_dir`` from its checkpoint, exactly where it stopped."""
        ckpt = load_checkpoint(Path(out_dir) / "checkpoint.pt", kind=TRAINING_KIND)
        config = replace(MAPPOConfig.from_dict(ckpt["config"]), **overrides)
        trainer = cls(config, curriculum_of(ckpt), ckpt["seed"], out_dir, n_uavs=ckpt["n_uavs"], placement=placement_of(ckpt))
        for name in ("actor", "critic", "value_norm", "actor_opt", "critic_opt"):
            getattr(trainer, name).load_state_dict(ckpt[name])
        for opt in (trainer.actor_opt, trainer.critic_opt):  # the loaded state carries the saving run's kernel choice
            for group in opt.param_groups:
                group["fused"] = opt.defaults["fused"]
        restore_common(trainer, ckpt)
        return trainer
