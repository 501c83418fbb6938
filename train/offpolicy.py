"""RMADDPG and RMATD3: recurrent multi-agent deterministic policy gradients, the paper's off-policy baselines.

One deterministic GRU actor shared by all agents, a = tanh(.) in [-1, 1]^3, explores with Gaussian
noise (exploration_noise) after a warm-up of uniform random actions. Centralised Q critics, shared
too, score agent i from every agent's flat observation and action in i's own-first order
(train/recurrent.py). Targets: y = r + gamma (1 - done) Q'(s', a'), a' from the target actor.
Target networks follow by soft updates (tau). An episode that ends before its step limit (every UAV
arrived or crashed) is terminal (done = 1, no bootstrap), and so is an agent's crash for that agent, whose
later steps (it is out of the world) are left out of every loss (death masking); the 100-step limit is a
truncation, as in TD3's reference code, so the critic, which cannot see the
step count, does not have to guess when time runs out; the last step before a truncation has no
stored next observation (the world resets) and is left out of the loss.

RMATD3 (`td3`): twin critics and the smaller of the two target values, clipped Gaussian noise on
the target actions (target policy smoothing), and an actor (and target) update only every
`policy_delay` critic updates. RMADDPG updates the actor and targets after every critic update.

Sequences: the replay buffer keeps each world's steps in order, with the hidden state the actor
entered each step with (zero at an episode start). A sample is a window of `burn_in + chunk_length
+ 1` consecutive steps of one world: it starts from the stored hidden state, replays the burn-in
without loss to refresh it (the stored state was made by an older actor), trains on the chunk, and
reads the step after the chunk for the last target. The GRU resets wherever an episode starts in
the window; the loss keeps only the chunk's steps of the episode the chunk starts in.

Actor loss for agent i: -Q_1(s, [mu(o_i), a_-i from the buffer]) (MADDPG's form), averaged over
agents and chunk steps. Update-to-data: one gradient step per `env_steps_per_gradient_step` env steps.
"""

from __future__ import annotations

import copy
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from torch import nn

from swarmnav.runtime.errors import SwarmnavError
from swarmnav.sim_hil.scenario import DEFAULT_PLACEMENT
from swarmnav.train.baseline_config import RMADDPGConfig, RMATD3Config
from swarmnav.train.checkpoint import save_atomic
from swarmnav.train.config import Curriculum
from swarmnav.train.recurrent import (
    ACTION_DIM,
    DeterministicRecurrentActor,
    QCritic,
    flat_observation,
    flat_observation_dim,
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


# -- the pieces of the update, tested on their own ------------------------------------------------
def td_targets(
    rewards: torch.Tensor, dones: torch.Tensor, next_q: torch.Tensor, next_q2: torch.Tensor | None, gamma: float
) -> torch.Tensor:
    """y = r + gamma (1 - done) Q'(s', a'); with a second target critic (TD3) Q' is the smaller of the two."""
    if next_q2 is not None:
        next_q = torch.min(next_q, next_q2)
    return rewards + gamma * (1.0 - dones) * next_q


def smoothed_target_actions(
    actions: torch.Tensor, noise_std: float, noise_clip: float, generator: torch.Generator
) -> torch.Tensor:
    """TD3's target policy smoothing: a' + clip(N(0, noise_std), -noise_clip, noise_clip), kept in [-1, 1]."""
    noise = (torch.randn(actions.shape, generator=generator) * noise_std).clamp(-noise_clip, noise_clip)
    return (actions + noise.to(actions.device)).clamp(-1.0, 1.0)


def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """p' <- p' + tau (p - p'), every parameter in one fused call (the same lerp per element)."""
    with torch.no_grad():
        torch._foreach_lerp_(list(target.parameters()), list(source.parameters()), tau)


# -- the centralised Q critics, computed without building the centralised inputs ------------------
# QCritic.forward(centralised(obs), centralised(actions)) materialises every agent's own-first copy of the joint
# observation, (..., N, N * D), normalises each copy and concatenates the actions: on this CPU most of a gradient
# step went into those copies, their LayerNorm and the input gradients of the first layer. The functions below give
# the same Q_i: the LayerNorm's statistics are those of the joint vector whatever its order, so one normalisation
# (without the affine part) serves every agent; the affine part is folded into the first layer's weights; and agent
# i's first layer over its own-first order is, over the joint vector in agent order, a block-circulant matrix whose
# block (i, q) is the first layer's block for position (q - i) mod N. One matrix product gives every agent's (and,
# with twin critics, every critic's) first layer, and no input gradient is needed where the inputs are data.
def normalised_joint(obs: torch.Tensor, eps: float) -> torch.Tensor:
    """The critics' LayerNorm of the joint observation without its affine part: (..., N, D) -> (..., N * D)."""
    joint = obs.flatten(-2)
    return nn.functional.layer_norm(joint, joint.shape[-1:], eps=eps)


def _stacked(weights: list[torch.Tensor]) -> torch.Tensor:
    return weights[0] if len(weights) == 1 else torch.cat(weights)


def _circulant(blocks: torch.Tensor) -> torch.Tensor:
    """(H, N, F) position blocks -> (H * N, N * F) with rows in (hidden, agent) order (so that the gather is one
    contiguous copy): row (h, i), column block q holds blocks[h, (q - i) % N]."""
    H, N, F = blocks.shape
    order = (torch.arange(N)[None, :] - torch.arange(N)[:, None]) % N  # [i, q] -> position of q in i's order
    return blocks[:, order.to(blocks.device), :].reshape(H * N, N * F)


def agent_q_values(
    critics: list[QCritic] | nn.ModuleList, joint_obs: torch.Tensor, actions: torch.Tensor,
    own_actions: torch.Tensor | None = None,
) -> list[torch.Tensor]:  # fmt: skip
    """Every critic's Q_i for every agent i: equal to critic(centralised(obs), centralised(actions)), (..., N) each.

    joint_obs (..., N * D) from normalised_joint; actions (..., N, 3). With own_actions (..., N, 3) agent i's own
    action in its own input is own_actions[..., i] and the others' are from actions (the actor loss, [mu(o_i), a_-i])."""
    N = actions.shape[-2]
    D = joint_obs.shape[-1] // N
    obs_weights, action_weights, biases = [], [], []
    for critic in critics:
        first, norm = critic.net[0], critic.obs_norm
        H = first.weight.shape[0]
        w_obs = first.weight[:, : N * D]
        obs_weights.append(_circulant((w_obs * norm.weight).reshape(H, N, D)))
        action_blocks = first.weight[:, N * D :].reshape(H, N, ACTION_DIM)
        if own_actions is not None:  # the own action (position 0, the diagonal blocks) comes from own_actions
            action_blocks = torch.cat([torch.zeros_like(action_blocks[:, :1]), action_blocks[:, 1:]], dim=1)
        action_weights.append(_circulant(action_blocks))
        biases.append((first.bias + w_obs @ norm.bias).repeat_interleave(N))
    batch_shape = joint_obs.shape[:-1]  # rows as one contiguous matrix: one matrix product, not one per sequence
    rows = joint_obs.reshape(-1, joint_obs.shape[-1]).contiguous()
    pre = nn.functional.linear(rows, _stacked(obs_weights), _stacked(biases))
    pre = pre + nn.functional.linear(actions.reshape(rows.shape[0], -1), _stacked(action_weights))
    pre = pre.reshape(*batch_shape, len(biases), -1, N).transpose(-1, -2)  # (..., critic, agent, hidden)
    if own_actions is not None:
        own = torch.stack([critic.net[0].weight[:, N * D : N * D + ACTION_DIM] for critic in critics])  # (C, H, 3)
        pre = pre + torch.einsum("...ia,cha->...cih", own_actions, own)
    return [critic.net[1:](pre[..., c, :, :].contiguous()).squeeze(-1) for c, critic in enumerate(critics)]


def actor_sequence(
    actor: DeterministicRecurrentActor, normalised_obs: torch.Tensor, h: torch.Tensor, first: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """actor.sequence(obs, h, first) from the input LayerNorm of obs without its affine part, (B, T, D), which the
    online and the target actor share (the same observations); the affine part is folded into the first layer, so
    no input gradient is computed for data."""
    core = actor.core
    norm, first_layer = core.input_norm, core.mlp[0]
    B, T, D = normalised_obs.shape
    rows = normalised_obs.reshape(B * T, D)  # one contiguous matrix product, not one per series
    first_out = nn.functional.linear(rows, first_layer.weight * norm.weight, first_layer.bias + first_layer.weight @ norm.bias)
    features = core.mlp[1:](first_out).reshape(B, T, -1)
    out = []
    for t in range(T):
        h = core.gru(features[:, t], h * (1.0 - first[:, t])[:, None])
        out.append(h)
    return torch.tanh(actor.head(core.output_norm(torch.stack(out, dim=1)))), h


WITHOUT_REPLAY = "checkpoint_without_replay.pt"  # beside checkpoint.pt: the run without its replay buffer


class SequenceReplay:
    """A ring of time steps per world: step a of every world lives in slot a % slots.

    Stored per world and step: every agent's flat observation, the hidden state the actor entered
    the step with, whether the step starts an episode, the episode's id, the actions, rewards and
    whether the agent's trajectory ended there terminally (`done`: no bootstrap; the episode ended early or the
    agent crashed) and whether the agent was flying when it acted (`alive`). A step that is not terminal and whose
    next step belongs to another episode (a truncation) has no target and is never trained on, nor is a step of a
    crashed agent.
    """

    FIELDS = ("obs", "hidden", "first", "episode", "action", "reward", "done", "alive")

    def __init__(self, capacity_env_steps: int, n_worlds: int, n_agents: int, obs_dim: int, hidden_dim: int) -> None:
        self.slots = capacity_env_steps // n_worlds
        s, w, n = self.slots, n_worlds, n_agents
        self.n_worlds = n_worlds
        self.obs = np.zeros((s, w, n, obs_dim), np.float32)
        self.hidden = np.zeros((s, w, n, hidden_dim), np.float32)
        self.first = np.zeros((s, w), bool)
        self.episode = np.full((s, w), -1, np.int64)
        self.action = np.zeros((s, w, n, ACTION_DIM), np.float32)
        self.reward = np.zeros((s, w, n), np.float32)
        self.done = np.zeros((s, w, n), bool)
        self.alive = np.zeros((s, w, n), bool)
        self.written = 0  # steps written so far (all worlds step together)

    @property
    def oldest(self) -> int:
        return max(0, self.written - self.slots)

    @property
    def env_steps(self) -> int:
        return (self.written - self.oldest) * self.n_worlds

    def add(self, obs, hidden, first, episode, action, reward, done, alive) -> None:
        """One step of every world: obs (W, N, D), hidden (W, N, H), first (W,), episode (W,), action (W, N, 3),
        reward (W, N), done (W, N) terminal, alive (W, N) flying when it acted."""
        slot = self.written % self.slots
        for name, value in zip(self.FIELDS, (obs, hidden, first, episode, action, reward, done, alive), strict=True):
            getattr(self, name)[slot] = value
        self.written += 1

    def can_sample(self, burn_in: int, chunk: int) -> bool:
        return self.written - 1 - chunk >= self.oldest + burn_in

    def sample(self, rng: np.random.Generator, n: int, burn_in: int, chunk: int) -> dict[str, np.ndarray]:
        """n windows of burn_in + chunk + 1 consecutive steps, each of one world.

        obs (n, W, N, D) and first (n, W) over the window; hidden (n, N, H) entering its first step;
        action, reward, done, mask (n, chunk, N, ...) for the chunk. mask keeps the steps of the episode the chunk
        starts in whose target is defined (the trajectory ended there, or its next step is stored) and whose agent
        was flying; episode (n, W) and start (n,) are returned for inspection."""
        if not self.can_sample(burn_in, chunk):
            raise ValueError(f"the replay holds {self.written} steps per world: too few for a window of {burn_in + chunk + 1}")
        start = rng.integers(self.oldest + burn_in, self.written - chunk, size=n)  # first chunk step
        world = rng.integers(0, self.n_worlds, size=n)
        times = (start - burn_in)[:, None] + np.arange(burn_in + chunk + 1)[None, :]
        slots, w = times % self.slots, world[:, None]
        train = slots[:, burn_in : burn_in + chunk]
        episode = self.episode[slots, w]
        in_chunk, after = episode[:, burn_in : burn_in + chunk], episode[:, burn_in + 1 :]
        done = self.done[train, w]
        same = (in_chunk == in_chunk[:, :1])[:, :, None]
        mask = same & (done | (after == in_chunk)[:, :, None]) & self.alive[train, w]
        return {
            "obs": self.obs[slots, w],
            "first": self.first[slots, w],
            "hidden": self.hidden[slots[:, 0], world],
            "action": self.action[train, w],
            "reward": self.reward[train, w],
            "done": done,
            "mask": mask,
            "episode": episode,
            "start": start,
            "world": world,
        }

    def state_dict(self) -> dict:
        """The slots written so far, as torch tensors (shared memory), so a checkpoint can be memory-mapped."""
        used = min(self.written, self.slots)
        return {"written": self.written, **{name: torch.from_numpy(getattr(self, name)[:used]) for name in self.FIELDS}}

    def load_state_dict(self, state: dict) -> None:
        used = min(int(state["written"]), self.slots)
        for name in self.FIELDS:
            current, value = getattr(self, name), state[name].numpy()
            if value.shape != (used,) + current.shape[1:]:
                raise SwarmnavError(f"replay {name} has shape {value.shape}, this run expects {(used,) + current.shape[1:]}")
            current[:used] = value
        self.written = int(state["written"])


class OffPolicyTrainer(RecurrentCurriculumTrainer):
    """Trains RMADDPG or RMATD3 (config.algo) over a curriculum; ``out_dir`` holds logs and checkpoints."""

    def __init__(
        self,
        config: RMADDPGConfig,
        curriculum: Curriculum,
        seed: int,
        out_dir: str | Path,
        *,
        n_uavs: int | None = None,
        placement: str = DEFAULT_PLACEMENT,
        checkpoint_every_updates: int = 25,
    ) -> None:
        super().__init__(
            config, curriculum, seed, out_dir, n_uavs=n_uavs, placement=placement,
            checkpoint_every_updates=checkpoint_every_updates,
        )  # fmt: skip
        self.td3 = config.td3
        self.policy_delay = config.policy_delay if isinstance(config, RMATD3Config) else 1
        N = self.n_agents = self.world_config(0).n_uavs
        self.obs_dim = flat_observation_dim(config.k)
        self.actor = DeterministicRecurrentActor(self.obs_dim, config.hidden_dim).to(self.device)
        self.critics = nn.ModuleList(QCritic(self.obs_dim, N, config.hidden_dim) for _ in range(2 if self.td3 else 1)).to(
            self.device
        )
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critics_target = copy.deepcopy(self.critics).requires_grad_(False)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr, foreach=True)
        self.critic_opt = torch.optim.Adam(self.critics.parameters(), lr=config.critic_lr, foreach=True)
        self.replay = SequenceReplay(config.replay_size, config.n_worlds, N, self.obs_dim, config.hidden_dim)
        self.replay_rng = np.random.default_rng(seed + 2)
        self.counters = {"critic_updates": 0, "actor_updates": 0, "next_episode": 0, "update_credit": 0}
        self.refill_env_steps = 0  # env steps the replay must hold before a gradient step (a resume without it)
        self._reset_memory()

    # -- worlds ---------------------------------------------------------------------------------
    def _new_episode_ids(self, count: int) -> np.ndarray:
        first = self.counters["next_episode"]
        self.counters["next_episode"] += count
        return np.arange(first, first + count, dtype=np.int64)

    def _reset_memory(self) -> None:
        W = self.config.n_worlds
        self.actor_h = torch.zeros(W * self.n_agents, self.config.hidden_dim, device=self.device)
        self.first = np.ones(W, np.float32)
        self.episode_ids = self._new_episode_ids(W)

    # -- collecting ------------------------------------------------------------------------------
    def _collect_step(self, explore_randomly: bool) -> None:
        cfg, world = self.config, self.world
        W, N, D, H = cfg.n_worlds, self.n_agents, self.obs_dim, cfg.hidden_dim
        obs = flat_observation(self.graph, self.config.flat_layout).reshape(W, N, D)
        first = torch.from_numpy(np.repeat(self.first, N)).to(self.device)
        hidden_in = self.actor_h * (1.0 - first)[:, None]
        with torch.no_grad():
            action, self.actor_h = self.actor.step(torch.from_numpy(obs).to(self.device).reshape(W * N, D), self.actor_h, first)
        if explore_randomly:  # the actor still runs, so its hidden state is the one a later step needs
            action = torch.rand(action.shape, generator=self.action_rng) * 2.0 - 1.0
        else:
            noise = torch.randn(action.shape, generator=self.action_rng).to(self.device)
            action = (action + cfg.exploration_noise * noise).clamp(-1.0, 1.0)
        action = action.cpu().numpy().reshape(W, N, ACTION_DIM)
        alive_before = world.alive.copy()
        step = world.step(action)
        # An episode that ends early (everyone arrived or crashed) is terminal; the step limit is a truncation
        # (TD3's convention), and the last step before it, whose next observation is gone with the reset, is left
        # out of the loss. An agent's crash is terminal for it (its later steps are masked: alive).
        terminal = np.zeros((W, N), bool)
        crash = world.config.collision_model == "crash"
        terminal |= alive_before & ~step.alive
        for w, result in step.finished:
            terminal[w] = result.steps < world.config.max_steps
            if crash:  # it crashed at this last step (the new episode's alive says nothing of it)
                terminal[w] |= alive_before[w] & (result.collisions > 0)
        self.replay.add(obs, hidden_in.cpu().numpy().reshape(W, N, H), self.first > 0, self.episode_ids, action,
                        step.rewards, terminal, alive_before)  # fmt: skip
        self.first = step.done.astype(np.float32)
        ended = np.flatnonzero(step.done)
        self.episode_ids[ended] = self._new_episode_ids(len(ended))
        self.recent.extend(r for _, r in step.finished)
        self.graph = step.graph

    # -- one gradient step -----------------------------------------------------------------------
    def _batch(self) -> dict[str, torch.Tensor]:
        cfg = self.config
        sample = self.replay.sample(self.replay_rng, cfg.sequences_per_batch(self.n_agents), cfg.burn_in, cfg.chunk_length)
        return {
            name: torch.from_numpy(sample[name]).to(self.device).float()
            for name in ("obs", "first", "hidden", "action", "reward", "done", "mask")
        }

    def gradient_step(self) -> dict[str, float]:
        """One critic update and, every policy_delay of them, one actor update and soft target update."""
        cfg = self.config
        batch = self._batch()
        S, window, N, D = batch["obs"].shape
        burn, L = cfg.burn_in, cfg.chunk_length
        # Every (sequence, agent) pair is one GRU series.
        series_obs = batch["obs"].transpose(1, 2).reshape(S * N, window, D)
        series_first = batch["first"][:, None, :].expand(S, N, window).reshape(S * N, window)
        h0 = batch["hidden"].reshape(S * N, -1)

        def per_step(x: torch.Tensor) -> torch.Tensor:  # (S * N, T, 3) -> (S, T, N, 3)
            return x.reshape(S, N, x.shape[1], ACTION_DIM).transpose(1, 2)

        mask = batch["mask"]
        count = mask.sum().clamp(min=1.0)
        normalised_obs = nn.functional.layer_norm(series_obs, (D,), eps=self.actor.core.input_norm.eps)  # both actors'
        # the critics' normalised joint observation over the chunk and the step after it: (S, L + 1, N * D)
        joint_obs = normalised_joint(batch["obs"][:, burn:], self.critics[0].obs_norm.eps)
        with torch.no_grad():
            next_actions, _ = actor_sequence(self.actor_target, normalised_obs, h0, series_first)
            next_actions = per_step(next_actions)[:, burn + 1 :]
            if self.td3:
                next_actions = smoothed_target_actions(next_actions, cfg.policy_noise, cfg.noise_clip, self.action_rng)
            next_q = agent_q_values(self.critics_target, joint_obs[:, 1:], next_actions)
            target = td_targets(batch["reward"], batch["done"], next_q[0], next_q[1] if self.td3 else None,
                                cfg.gamma)  # fmt: skip
        q = agent_q_values(self.critics, joint_obs[:, :L], batch["action"])
        critic_loss = sum((((qi - target) ** 2) * mask).sum() / count for qi in q)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        nn.utils.clip_grad_norm_(self.critics.parameters(), cfg.max_grad_norm)
        self.critic_opt.step()
        self.counters["critic_updates"] += 1
        stats = {"value_loss": float(critic_loss.detach()) / len(q), "q_mean": float((q[0].detach() * mask).sum() / count)}

        if self.counters["critic_updates"] % self.policy_delay == 0:
            h = h0
            if burn > 0:
                with torch.no_grad():  # burn-in: refresh the stored hidden state, no gradient
                    _, h = actor_sequence(self.actor, normalised_obs[:, :burn], h0, series_first[:, :burn])
            mu, _ = actor_sequence(self.actor, normalised_obs[:, burn : burn + L], h, series_first[:, burn : burn + L])
            self.critics[0].requires_grad_(False)
            q_policy = agent_q_values(self.critics[:1], joint_obs[:, :L], batch["action"], own_actions=per_step(mu))[0]
            actor_loss = -(q_policy * mask).sum() / count
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
            self.critics[0].requires_grad_(True)
            nn.utils.clip_grad_norm_(self.actor.parameters(), cfg.max_grad_norm)
            self.actor_opt.step()
            soft_update(self.actor_target, self.actor, cfg.tau)
            soft_update(self.critics_target, self.critics, cfg.tau)
            self.counters["actor_updates"] += 1
            stats["policy_loss"] = float(actor_loss.detach())
        return stats

    # -- the loop ------------------------------------------------------------------------------
    def iterate(self) -> tuple[int, dict[str, float]]:
        """steps_per_iteration steps of every world, with a gradient step per env_steps_per_gradient_step env steps."""
        cfg = self.config
        if self.world is None:
            self._open_stage(self.progress.stage)
        totals: dict[str, list[float]] = {"value_loss": [], "q_mean": [], "policy_loss": []}
        for t in range(cfg.steps_per_iteration):
            env_steps = self.progress.env_steps + t * cfg.n_worlds
            warm = env_steps < cfg.random_warmup_env_steps
            self._collect_step(explore_randomly=warm)
            if warm or not self.replay.can_sample(cfg.burn_in, cfg.chunk_length):
                continue
            if self.refill_env_steps:  # resumed without its replay: learn again once it has refilled
                if self.replay.env_steps < self.refill_env_steps:
                    continue
                self.refill_env_steps = 0
            self.counters["update_credit"] += cfg.n_worlds
            while self.counters["update_credit"] >= cfg.env_steps_per_gradient_step:
                self.counters["update_credit"] -= cfg.env_steps_per_gradient_step
                for key, value in self.gradient_step().items():
                    totals[key].append(value)
        stats = {k: float(np.mean(v)) if v else float("nan") for k, v in totals.items()}
        stats["action_std"] = cfg.exploration_noise
        stats["critic_updates"] = self.counters["critic_updates"]
        stats["actor_updates"] = self.counters["actor_updates"]
        stats["replay_env_steps"] = self.replay.env_steps
        return cfg.steps_per_iteration * cfg.n_worlds, stats

    # -- checkpoints ---------------------------------------------------------------------------
    def save_checkpoint(self, path: Path | None = None) -> Path:
        """Everything, the replay buffer included (about replay_size x 12 KB with 5 UAVs), and beside it the same
        without the replay (`WITHOUT_REPLAY`, 3.5 MB for RMATD3): what a run keeps in git to go on elsewhere (`resume`)."""
        path = path or self.out_dir / "checkpoint.pt"
        payload = self._checkpoint_payload()
        save_atomic({k: v for k, v in payload.items() if k != "replay"}, path.with_name(WITHOUT_REPLAY))
        save_atomic(payload, path)
        return path

    def _checkpoint_payload(self) -> dict:
        return {
            **common_checkpoint(self),
            "actor": self.actor.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "critics": self.critics.state_dict(),
            "critics_target": self.critics_target.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "replay": self.replay.state_dict(),
            "replay_rng": self.replay_rng.bit_generator.state,
            "counters": dict(self.counters),
            "memory": {"actor_h": self.actor_h.cpu(), "first": self.first.copy(), "episode_ids": self.episode_ids.copy()},
            "refill_env_steps": self.refill_env_steps,
        }

    @classmethod
    def resume(cls, out_dir: str | Path, **overrides) -> OffPolicyTrainer:
        """Continue the run in ``out_dir`` from its checkpoint, exactly where it stopped. A checkpoint without its
        replay (`WITHOUT_REPLAY`, copied to checkpoint.pt) continues with everything else as it was and an empty
        replay, which refills from the current actor and its exploration noise: no gradient step until it holds
        `random_warmup_env_steps` env steps again (as at the start of the run, whose warm-up also trains on
        nothing), then the update-to-data schedule goes on."""
        ckpt = load_run_file(Path(out_dir) / "checkpoint.pt", kind=RECURRENT_TRAINING_KIND)
        if ckpt["algo"] not in ("rmaddpg", "rmatd3"):
            raise SwarmnavError(f"{out_dir}: holds a {ckpt['algo']} run, not rmaddpg or rmatd3")
        config = replace(RMADDPGConfig.from_dict(ckpt["config"]), **overrides)
        trainer = cls(config, curriculum_of(ckpt), ckpt["seed"], out_dir, n_uavs=ckpt["n_uavs"], placement=placement_of(ckpt))
        for name in ("actor", "actor_target", "critics", "critics_target", "actor_opt", "critic_opt"):
            getattr(trainer, name).load_state_dict(ckpt[name])
        if "replay" in ckpt:
            trainer.replay.load_state_dict(ckpt["replay"])
            trainer.refill_env_steps = int(ckpt.get("refill_env_steps", 0))
        else:  # the replay stayed behind: refill it before learning from it
            trainer.refill_env_steps = min(config.random_warmup_env_steps, config.replay_size)
            print(f"{out_dir}: resuming without the replay buffer; it refills with {trainer.refill_env_steps:,} env "
                  f"steps of the current actor before the next gradient step", flush=True)  # fmt: skip
        trainer.replay_rng.bit_generator.state = ckpt["replay_rng"]
        trainer.counters = dict(ckpt["counters"])
        restore_common(trainer, ckpt)
        if trainer.world is not None:
            memory = ckpt["memory"]
            trainer.actor_h = memory["actor_h"].to(trainer.device)
            trainer.first = np.array(memory["first"], np.float32)
            trainer.episode_ids = np.array(memory["episode_ids"], np.int64)
        return trainer
