"""Hyperparameters of the MAPPO family and the curriculum presets, with documented defaults.

Field names follow the paper's Table 1 where it names the quantity. Everything the paper
leaves open takes the value of the MAPPO literature (marlbenchmark/on-policy) unless a
comment says why not. docs/TRAINING.md explains each choice.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.graph import self_dim
from swarmnav.sim_hil.scenario import BOUNDARIES, COLLISION_MODELS, COLLISION_REWARDS, D_OTHER_MEASURES

GRAPH_ALGORITHMS = ("ec-informappo", "informappo")
# The paper's baselines on the flat observation (train/baseline_config.py, docs/BASELINES.md).
BASELINE_ALGORITHMS = ("rmappo", "rmaddpg", "rmatd3")
ALGORITHMS = GRAPH_ALGORITHMS + BASELINE_ALGORITHMS


@dataclass
class MAPPOConfig:
    algo: str = "ec-informappo"
    # Table 1
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_ratio: float = 0.2
    actor_lr: float = 3e-4
    critic_lr: float = 1e-3
    gnn_layers: int = 2
    hidden_dim: int = 64
    attention_heads: int = 1  # the paper's single head; more heads attend to several neighbours at once
    minibatch_size: int = 1024  # agent transitions per minibatch (rounded to whole env steps)
    buffer_size: int = 32000  # agent transitions per update = n_worlds * rollout_steps * n_agents (Table 1: 32768)
    # Left open by the paper (MAPPO defaults unless noted)
    n_worlds: int = 64  # worlds stepped in parallel; 64 x 100 steps x 5 agents = buffer_size
    ppo_epochs: int = 5
    entropy_coef: float = 0.005
    value_loss_coef: float = 1.0
    max_grad_norm: float = 10.0
    huber_delta: float = 10.0
    value_norm: bool = True
    value_clip: float = 0.2
    advantage_norm: bool = True
    # Learning-rate schedule: "constant" (MAPPO's default, and ours since the gate: +3.8 points of validation success
    # on easy and +2.1 on hard against the decay, docs/TRAINING.md); "curriculum" decays linearly to 5 % over the
    # whole curriculum; "stage" restarts the decay in every stage (it starved the short easy stage).
    lr_schedule: str = "constant"
    # The training worlds' collision reward (WorldConfig.collision_reward): "event" pays -100 when a contact begins,
    # "contact" for every step in contact. Evaluation is the same either way. docs/TRAINING.md.
    collision_reward: str = "event"
    # The training world's collision model, walls and safety distance (WorldConfig.collision_model, boundary,
    # d_other; docs/GATE.md). "crash" ends a UAV's flight at its first collision, as the paper's world.
    collision_model: str = "crash"
    boundary: str = "collision"
    d_other: str = "surface"
    # Probability that a new training episode replays a recent training scenario in which some UAV failed
    # (train/runner.py TrainingSeeds, after Prioritized Level Replay); 0 draws every scenario fresh. docs/TRAINING.md.
    replay_failed: float = 0.0
    # The observation's stall memory (WorldConfig.stall_horizon_s, runtime/graph.py stall_update): 0 is the paper's
    # memoryless observation; a horizon in seconds adds the self feature "stall". A fine-tune from a run without it
    # starts with that input's weights at zero (the same actions). docs/TRAINING.md, "Decisions".
    stall_horizon_s: float = 0.0
    k: int = 24  # graph slots (docs/WORLD.md: neighbourhood statistics of the hard scenario)
    torch_threads: int = 1  # measured as fast as 2 on this 2-core machine (docs/TRAINING.md)
    device: str = "auto"  # "auto" uses CUDA when a GPU is present, else CPU
    # torch.compile the PPO minibatch (forward, losses and backward) and use the fused Adam: faster updates after a
    # one-time compile at the start of a process (docs/TRAINING.md "Speed"); needs a C++ compiler on CPU.
    compile: bool = False
    # Processes sharing each PPO update: 1 runs it in the trainer's process; 2 runs the critic's half in a worker
    # process at the same time as the actor's (train/parallel_update.py), the same update on both cores of a 2-core
    # machine (docs/TRAINING.md "Speed"). CPU only.
    update_procs: int = 1
    # Processes stepping the rollout's worlds: 1 steps them in the trainer's process; 2 steps half of them in a worker
    # process at the same time (sim_hil/parallel_world.py), the same numbers on both cores (docs/TRAINING.md "Speed").
    rollout_procs: int = 1
    # The actor's log_std at the start of the run: None is -0.5 for a fresh run and the loaded value for a
    # fine-tune (init_from); a number sets it in either case.
    init_log_std: float | None = None
    # Fine-tuning (`swarmnav train --init-from`): the training checkpoint whose actor, critic and value
    # normaliser this run starts from (optimisers and progress start fresh), and the env steps it had trained.
    init_from: str = ""
    init_env_steps: int = 0

    def __post_init__(self) -> None:
        if self.lr_schedule not in ("curriculum", "stage", "constant"):
            raise SwarmnavError(f"unknown lr_schedule {self.lr_schedule!r}: curriculum, stage or constant")
        if self.collision_reward not in COLLISION_REWARDS:
            raise SwarmnavError(f"unknown collision_reward {self.collision_reward!r}: {' or '.join(COLLISION_REWARDS)}")
        for name, allowed in (("collision_model", COLLISION_MODELS), ("boundary", BOUNDARIES),
                              ("d_other", D_OTHER_MEASURES)):  # fmt: skip
            if getattr(self, name) not in allowed:
                raise SwarmnavError(f"unknown {name} {getattr(self, name)!r}: choose one of {', '.join(allowed)}")
        if not 0.0 <= self.replay_failed < 1.0:
            raise SwarmnavError(f"replay_failed must be in [0, 1), got {self.replay_failed}")
        if self.update_procs not in (1, 2):
            raise SwarmnavError(f"update_procs must be 1 or 2 (the actor's and the critic's halves), got {self.update_procs}")
        if self.rollout_procs not in (1, 2):
            raise SwarmnavError(f"rollout_procs must be 1 or 2 (the worlds in halves), got {self.rollout_procs}")
        if self.rollout_procs == 2 and self.n_worlds < 2:
            raise SwarmnavError(f"rollout_procs 2 splits the worlds in halves: needs n_worlds >= 2, got {self.n_worlds}")
        if not self.stall_horizon_s >= 0.0:
            raise SwarmnavError(f"stall_horizon_s must be 0 (off) or a positive horizon in seconds, got {self.stall_horizon_s}")
        if self.algo not in GRAPH_ALGORITHMS:
            raise SwarmnavError(f"unknown algorithm {self.algo!r}: choose one of {', '.join(GRAPH_ALGORITHMS)}")

    @property
    def tied_edge(self) -> bool:
        return self.algo == "informappo"

    @property
    def self_dim(self) -> int:
        return self_dim(self.stall_horizon_s)

    def rollout_steps(self, n_agents: int) -> int:
        return max(1, self.buffer_size // (self.n_worlds * n_agents))

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> MAPPOConfig:
        """Read a saved config, including those written before lr_schedule existed."""
        data = dict(data)
        if "anneal_lr" in data:
            data["lr_schedule"] = "stage" if data.pop("anneal_lr") else "constant"
        if "collision_model" not in data:  # written before crash semantics: trained in the fly-on world
            data["collision_model"] = "fly-on"
        if data.pop("progress_reward", "euclidean") != "euclidean":  # the geodesic progress reward is gone
            raise SwarmnavError(
                "this run trained with the geodesic progress reward, which swarmnav no longer has "
                "(measured no better than the paper's, docs/TRAINING.md)"
            )
        return cls(**data)


@dataclass(frozen=True)
class Stage:
    scenario: str
    env_steps: int


@dataclass(frozen=True)
class Curriculum:
    name: str
    stages: tuple[Stage, ...] = field(default_factory=tuple)

    @property
    def total_env_steps(self) -> int:
        return sum(s.env_steps for s in self.stages)


def curriculum_preset(name: str, scenario: str = "hard", total_env_steps: int = 5_000_000) -> Curriculum:
    """`cl` easy -> medium -> hard (20/30/50% of the budget), `cl-3m-2m` medium 60% -> hard 40%,
    `none` one scenario from scratch. Fractions are of ``total_env_steps`` (5M by default)."""
    t = total_env_steps
    if name == "cl":
        easy, medium = int(0.2 * t), int(0.3 * t)
        stages = (Stage("easy", easy), Stage("medium", medium), Stage("hard", t - easy - medium))
    elif name == "cl-3m-2m":
        medium = int(0.6 * t)
        stages = (Stage("medium", medium), Stage("hard", t - medium))
    elif name == "none":
        stages = (Stage(scenario, t),)
    else:
        raise SwarmnavError(f"unknown curriculum {name!r}: choose cl, cl-3m-2m or none")
    return Curriculum(name, stages)
