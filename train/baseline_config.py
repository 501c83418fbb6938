"""Hyperparameters of the paper's baselines (RMAPPO, RMADDPG, RMATD3), one dataclass per algorithm.

Table 1 gives gamma, the learning rates, the hidden width and the minibatch; RMAPPO keeps every
other PPO setting of `MAPPOConfig`, so that it differs from EC-InforMAPPO only in its networks
(flat observation and GRUs instead of graph attention). The off-policy fields take the standard
values of the MADDPG / TD3 literature. docs/BASELINES.md gives the reasons.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from swarmnav.runtime.errors import SwarmnavError


@dataclass
class RMAPPOConfig:
    algo: str = "rmappo"
    # Table 1
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_ratio: float = 0.2
    actor_lr: float = 3e-4
    critic_lr: float = 1e-3
    hidden_dim: int = 64
    minibatch_size: int = 1024  # agent transitions per minibatch, as whole chunks (102 chunks of 10)
    buffer_size: int = 32000  # agent transitions per update = n_worlds * rollout_steps * n_agents
    # As MAPPOConfig (the MAPPO defaults), so that RMAPPO and EC-InforMAPPO differ only in their networks
    n_worlds: int = 64
    ppo_epochs: int = 5
    entropy_coef: float = 0.005
    value_loss_coef: float = 1.0
    max_grad_norm: float = 10.0
    huber_delta: float = 10.0
    value_clip: float = 0.2
    advantage_norm: bool = True
    lr_schedule: str = "constant"  # see MAPPOConfig
    # Recurrence (marlbenchmark/on-policy's rmappo: data_chunk_length 10, one GRU layer)
    chunk_length: int = 10  # BPTT chunk, env steps; a rollout is cut into chunks of this length
    k: int = 24  # graph slots flattened into the observation
    torch_threads: int = 1
    device: str = "auto"

    def __post_init__(self) -> None:
        if self.algo != "rmappo":
            raise SwarmnavError(f"RMAPPOConfig is for rmappo, got {self.algo!r}")
        if self.lr_schedule not in ("curriculum", "stage", "constant"):
            raise SwarmnavError(f"unknown lr_schedule {self.lr_schedule!r}: curriculum, stage or constant")
        if self.chunk_length < 1:
            raise SwarmnavError(f"chunk_length must be at least 1, got {self.chunk_length}")

    def rollout_steps(self, n_agents: int) -> int:
        """Env steps per world per update: buffer_size's share, rounded down to whole chunks (at least one)."""
        steps = self.buffer_size // (self.n_worlds * n_agents)
        return max(self.chunk_length, steps // self.chunk_length * self.chunk_length)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> RMAPPOConfig:
        return cls(**data)


@dataclass
class RMADDPGConfig:
    algo: str = "rmaddpg"
    # Table 1
    gamma: float = 0.99
    actor_lr: float = 3e-4
    critic_lr: float = 1e-3
    hidden_dim: int = 64
    minibatch_size: int = 1024  # agent transitions per gradient step, as whole chunks: 1024 // (10 x 5) = 20 chunks
    # MADDPG / TD3 literature
    tau: float = 0.005  # soft target update, p' <- tau p + (1 - tau) p'
    exploration_noise: float = 0.1  # std of the Gaussian added to the actor's action while collecting
    max_grad_norm: float = 10.0  # marlbenchmark/off-policy
    replay_size: int = 100_000  # env steps kept (1,000 full episodes); about 1.2 GB with 5 UAVs and K = 24
    random_warmup_env_steps: int = 10_000  # uniform random actions first (TD3's start steps); learning starts after
    # Sequences (stored hidden states plus a burn-in, R2D2 style)
    chunk_length: int = 10  # env steps a sampled sequence trains on (as RMAPPO's chunk)
    burn_in: int = 10  # env steps replayed before the chunk, without loss, to refresh the stored hidden state
    # Data collection: env steps per gradient step is the update-to-data knob (docs/BASELINES.md)
    n_worlds: int = 16
    # one gradient step per 100 env steps: MADDPG's own code (an update every 100 steps, batch 1024) and
    # marlbenchmark/off-policy's recurrent runner (one per episode, here 100 steps); 16 before (docs/BASELINES.md "Speed")
    env_steps_per_gradient_step: int = 100
    steps_per_iteration: int = 100  # steps of all worlds between log rows (1,600 env steps)
    k: int = 24
    torch_threads: int = 1
    device: str = "auto"

    def __post_init__(self) -> None:
        if self.algo not in ("rmaddpg", "rmatd3"):
            raise SwarmnavError(f"unknown off-policy algorithm {self.algo!r}: rmaddpg or rmatd3")
        if self.replay_size < self.n_worlds * (self.burn_in + self.chunk_length + 1):
            raise SwarmnavError(f"replay_size {self.replay_size} cannot hold one sequence per world; raise it")
        if self.env_steps_per_gradient_step < 1:
            raise SwarmnavError("env_steps_per_gradient_step must be at least 1")

    @property
    def td3(self) -> bool:
        return self.algo == "rmatd3"

    def sequences_per_batch(self, n_agents: int) -> int:
        return max(1, self.minibatch_size // (self.chunk_length * n_agents))

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> RMADDPGConfig:
        data = dict(data)
        return (RMATD3Config if data.get("algo") == "rmatd3" else RMADDPGConfig)(**data)


@dataclass
class RMATD3Config(RMADDPGConfig):
    """RMADDPG plus TD3's three changes (Fujimoto et al. 2018 defaults, as MATD3 uses them)."""

    algo: str = "rmatd3"
    policy_noise: float = 0.2  # std of the smoothing noise on target actions (action units, [-1, 1])
    noise_clip: float = 0.5  # the smoothing noise is clipped to +-noise_clip
    policy_delay: int = 2  # one actor (and target) update per policy_delay critic updates

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.algo != "rmatd3":
            raise SwarmnavError(f"RMATD3Config is for rmatd3, got {self.algo!r}")
        if self.policy_delay < 1:
            raise SwarmnavError(f"policy_delay must be at least 1, got {self.policy_delay}")


BASELINE_CONFIGS = {"rmappo": RMAPPOConfig, "rmaddpg": RMADDPGConfig, "rmatd3": RMATD3Config}


def baseline_config(algo: str, **overrides) -> RMAPPOConfig | RMADDPGConfig:
    """The default configuration of a baseline, with overrides."""
    if algo not in BASELINE_CONFIGS:
        raise SwarmnavError(f"unknown baseline {algo!r}: choose rmappo, rmaddpg or rmatd3")
    return BASELINE_CONFIGS[algo](**overrides)
