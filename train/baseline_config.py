"""Hyperparameters of the paper's baselines (RMAPPO, RMADDPG, RMATD3), one dataclass per algorithm.

Table 1 gives gamma, the learning rates, the hidden width and the minibatch. RMAPPO holds the same PPOConfig as
EC-InforMAPPO, so that the two differ only in their networks (flat observation and GRUs instead of graph attention);
every algorithm holds the same TrainingWorldConfig. The off-policy fields take the standard values of the MADDPG /
TD3 literature. docs/BASELINES.md gives the reasons.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from swarmnav.runtime.errors import SwarmnavError
from swarmnav.train.config import (
    ACTION_SQUASHES,
    FLAT_LAYOUTS,
    RECURRENCES,
    PPOConfig,
    TrainingWorldConfig,
    saved_config,
)
from swarmnav.train.options import build, check_options, option, part


def check_flat_layout(config) -> None:
    if config.flat_layout == "typed" and config.k < 7:
        raise SwarmnavError(f"k {config.k}: the typed flat layout needs at least 7 slots (the target and the six walls)")


@dataclass
class RMAPPOConfig:
    algo: str = option("rmappo", "recurrent MAPPO on the flat observation", choices=("rmappo",))
    ppo: PPOConfig = part(PPOConfig)
    world: TrainingWorldConfig = part(TrainingWorldConfig)
    hidden_dim: int = option(64, "hidden width of the actor and the critic (Table 1)", low=1, high=4096)
    n_worlds: int = option(64, "worlds stepped in parallel", low=1, high=4096)
    # Recurrence (marlbenchmark/on-policy's rmappo: data_chunk_length 10, one GRU layer)
    chunk_length: int = option(10, "BPTT chunk, env steps: a rollout is cut into chunks of this length", low=1)
    k: int = option(24, "graph slots flattened into the observation", low=1)
    flat_layout: str = option("typed", "where each entity goes in the flat observation: typed, fixed places by entity "
                              "type (target, walls, UAVs, obstacles); nearest, the graph's nearest-first order, on "
                              "which the baselines never arrived (train/recurrent.py)", choices=FLAT_LAYOUTS)  # fmt: skip
    critic_input: str = option("central", "what the value critic sees: central, every agent's flat observation, own "
                               "first (MAPPO's use_centralized_V); local, the agent's own (IPPO's)",
                               choices=("central", "local"))  # fmt: skip
    action_squash: str = option("tanh", "how the Gaussian's draw u becomes the action: tanh, a = tanh(u) (as the graph "
                                "actors); clip, a = clip(u, -1, 1) (the MAPPO reference's: the environment clips)",
                                choices=ACTION_SQUASHES)  # fmt: skip
    recurrence: str = option("gru", "what actor and critic remember: gru, a GRU cell after the MLP (MAPPO's "
                             "use_recurrent_policy, the R of RMAPPO); none, the MLP alone (MAPPO's feed-forward base)",
                             choices=RECURRENCES)  # fmt: skip
    torch_threads: int = option(1, "torch threads", low=1, high=256, speed=True)
    device: str = option("auto", "torch device: auto is CUDA when a GPU is present, else CPU (or cpu, cuda, cuda:N, "
                         "mps)", pattern=r"auto|cpu|cuda(:[0-9]+)?|mps", speed=True)  # fmt: skip

    def __post_init__(self) -> None:
        check_options(self)
        check_flat_layout(self)

    def rollout_steps(self, n_agents: int) -> int:
        """Env steps per world per update: buffer_size's share, rounded down to whole chunks (at least one)."""
        steps = self.ppo.buffer_size // (self.n_worlds * n_agents)
        return max(self.chunk_length, steps // self.chunk_length * self.chunk_length)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> RMAPPOConfig:
        return saved_config(cls, data)


@dataclass
class RMADDPGConfig:
    algo: str = option("rmaddpg", "recurrent MADDPG (rmatd3: with TD3's three changes)", choices=("rmaddpg", "rmatd3"))
    world: TrainingWorldConfig = part(TrainingWorldConfig)
    # Table 1
    gamma: float = option(0.99, "discount factor (Table 1)", low=0.0, high=1.0)
    actor_lr: float = option(3e-4, "the actor's Adam learning rate (Table 1)", low=0.0)
    critic_lr: float = option(1e-3, "the critic's Adam learning rate (Table 1)", low=0.0)
    hidden_dim: int = option(64, "hidden width of the actor and the critic (Table 1)", low=1, high=4096)
    minibatch_size: int = option(1024, "agent transitions per gradient step, as whole chunks: 1024 // (10 x 5) = 20 "
                                 "chunks", low=1)  # fmt: skip
    # MADDPG / TD3 literature
    tau: float = option(0.005, "soft target update, p' <- tau p + (1 - tau) p'", low=0.0, high=1.0)
    exploration_noise: float = option(0.1, "std of the Gaussian added to the actor's action while collecting",
                                      low=0.0)  # fmt: skip
    max_grad_norm: float = option(10.0, "each network's gradient is clipped to this norm (marlbenchmark/off-policy)",
                                  low=0.0)  # fmt: skip
    replay_size: int = option(100_000, "env steps the replay keeps (1,000 full episodes; about 1.2 GB with 5 UAVs "
                              "and K = 24)", low=1)  # fmt: skip
    random_warmup_env_steps: int = option(10_000, "uniform random actions first (TD3's start steps); learning "
                                          "starts after", low=0)  # fmt: skip
    # Sequences (stored hidden states plus a burn-in, R2D2 style)
    chunk_length: int = option(10, "env steps a sampled sequence trains on", low=1)
    burn_in: int = option(10, "env steps replayed before the chunk, without loss, to refresh the stored hidden state",
                          low=0)  # fmt: skip
    # Data collection: env steps per gradient step is the update-to-data knob (docs/BASELINES.md)
    n_worlds: int = option(16, "worlds stepped in parallel", low=1, high=4096)
    env_steps_per_gradient_step: int = option(100, "env steps collected per gradient step (100: MADDPG's own code, an "
                                              "update every 100 steps, and marlbenchmark's one per episode; 16 before, "
                                              "docs/BASELINES.md Speed)", low=1)  # fmt: skip
    steps_per_iteration: int = option(100, "steps of all worlds between log rows (1,600 env steps)", low=1)
    k: int = option(24, "graph slots flattened into the observation", low=1)
    flat_layout: str = option("typed", "where each entity goes in the flat observation: typed, fixed places by entity "
                              "type (target, walls, UAVs, obstacles); nearest, the graph's nearest-first order, on "
                              "which the baselines never arrived (train/recurrent.py)", choices=FLAT_LAYOUTS)  # fmt: skip
    torch_threads: int = option(1, "torch threads", low=1, high=256, speed=True)
    device: str = option("auto", "torch device: auto is CUDA when a GPU is present, else CPU (or cpu, cuda, cuda:N, "
                         "mps)", pattern=r"auto|cpu|cuda(:[0-9]+)?|mps", speed=True)  # fmt: skip

    def __post_init__(self) -> None:
        check_options(self)
        check_flat_layout(self)
        if self.world.replay_failed:
            raise SwarmnavError(f"{self.algo} draws every training scenario fresh: replay_failed must be 0, got "
                                f"{self.world.replay_failed}")  # fmt: skip
        if self.replay_size < self.n_worlds * (self.burn_in + self.chunk_length + 1):
            raise SwarmnavError(f"replay_size {self.replay_size} cannot hold one sequence per world; raise it")

    @property
    def td3(self) -> bool:
        return self.algo == "rmatd3"

    def sequences_per_batch(self, n_agents: int) -> int:
        return max(1, self.minibatch_size // (self.chunk_length * n_agents))

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> RMADDPGConfig:
        return saved_config(RMATD3Config if data.get("algo") == "rmatd3" else RMADDPGConfig, data)


@dataclass
class RMATD3Config(RMADDPGConfig):
    """RMADDPG plus TD3's three changes (Fujimoto et al. 2018 defaults, as MATD3 uses them)."""

    algo: str = option("rmatd3", "recurrent MATD3", choices=("rmatd3",))
    policy_noise: float = option(0.2, "std of the smoothing noise on target actions (action units, [-1, 1])", low=0.0)
    noise_clip: float = option(0.5, "the smoothing noise is clipped to +-noise_clip", low=0.0)
    policy_delay: int = option(2, "one actor (and target) update per policy_delay critic updates", low=1)


BASELINE_CONFIGS = {"rmappo": RMAPPOConfig, "rmaddpg": RMADDPGConfig, "rmatd3": RMATD3Config}


def baseline_config(algo: str, **overrides) -> RMAPPOConfig | RMADDPGConfig:
    """The default configuration of a baseline, with overrides (options by name, wherever they sit)."""
    if algo not in BASELINE_CONFIGS:
        raise SwarmnavError(f"unknown baseline {algo!r}: choose rmappo, rmaddpg or rmatd3")
    return build(BASELINE_CONFIGS[algo], **overrides)
