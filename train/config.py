"""Hyperparameters of the MAPPO family and the curriculum presets, with documented defaults.

Field names follow the paper's Table 1 where it names the quantity. Everything the paper
leaves open takes the value of the MAPPO literature (marlbenchmark/on-policy) unless a
comment says why not. docs/TRAINING.md explains each choice.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields

from swarmnav.runtime.errors import SwarmnavError
from swarmnav.sim_hil.scenario import BOUNDARIES, COLLISION_MODELS, COLLISION_REWARDS, D_OTHER_MEASURES
from swarmnav.train.options import build, check_options, derived, flatten_saved, option, part

GRAPH_ALGORITHMS = ("ec-informappo", "informappo")
# The paper's baselines on the flat observation (train/baseline_config.py, docs/BASELINES.md).
BASELINE_ALGORITHMS = ("rmappo", "rmaddpg", "rmatd3")
FLAT_LAYOUTS = ("typed", "nearest")  # the baselines' flat observation (train/recurrent.py)
# How RMAPPO's Gaussian draw u becomes the action: tanh (a = tanh(u), the graph actors' squash) or clip
# (a = clip(u, -1, 1), the MAPPO reference's DiagGaussian with the environment clipping).
ACTION_SQUASHES = ("tanh", "clip")
# What RMAPPO's actor and critic remember: gru (MAPPO's use_recurrent_policy, the R of RMAPPO) or none (its
# feed-forward MLP base: the same layers without the GRU cell).
RECURRENCES = ("gru", "none")
ALGORITHMS = GRAPH_ALGORITHMS + BASELINE_ALGORITHMS
LR_SCHEDULES = ("constant", "curriculum", "stage")
# A run that observed the stall memory (a 7th self feature, stall_horizon_s > 0): swarmnav no longer builds it.
STALL_MEMORY_GONE = ("trained with the stall memory (stall_horizon_s {:g}), a 7th self feature that swarmnav no longer "
                     "builds (measured unused, docs/TRAINING.md): train or fly a model without it")  # fmt: skip


@dataclass
class TrainingWorldConfig:
    """The world and reward every algorithm trains in (sim_hil.scenario.WorldConfig's training fields) and how its
    scenarios are drawn. Evaluation flies the paper's world whatever these say (docs/GATE.md)."""

    collision_model: str = option("crash", "crash: a UAV's flight ends at its first collision (the paper's world); "
                                  "fly-on: it flies on (docs/WORLD.md)", choices=COLLISION_MODELS)  # fmt: skip
    boundary: str = option("collision", "the arena walls: a collision, or a stop without penalty", choices=BOUNDARIES)
    d_other: str = option("centre", "the safety term's distance to the other UAVs: between centres (the paper's "
                          "d_ij; docs/GATE.md), or between surfaces", choices=D_OTHER_MEASURES)  # fmt: skip
    collision_reward: str = option("event", "event: -100 when a contact begins; contact: -100 for every step in "
                                   "contact (docs/TRAINING.md)", choices=COLLISION_REWARDS)  # fmt: skip
    replay_failed: float = option(0.0, "probability that a new episode replays a recent training scenario in which "
                                  "some UAV failed (after Prioritized Level Replay, train/runner.py TrainingSeeds); 0 "
                                  "draws every scenario fresh", low=0.0)  # fmt: skip

    def __post_init__(self) -> None:
        check_options(self)
        if not self.replay_failed < 1.0:
            raise SwarmnavError(f"replay_failed must be in [0, 1), got {self.replay_failed}")


@dataclass
class PPOConfig:
    """PPO's hyperparameters, shared by EC-InforMAPPO / InforMAPPO (MAPPOConfig) and RMAPPO (RMAPPOConfig), so that
    those differ only in their networks: Table 1 where the paper names them, MAPPO's defaults (marlbenchmark/on-policy)
    elsewhere."""

    gamma: float = option(0.99, "discount factor (Table 1)", low=0.0, high=1.0)
    gae_lambda: float = option(0.95, "GAE lambda (Table 1)", low=0.0, high=1.0)
    clip_ratio: float = option(0.2, "PPO's clip of the probability ratio (Table 1)", low=0.0)
    actor_lr: float = option(3e-4, "the actor's Adam learning rate (Table 1)", low=0.0)
    critic_lr: float = option(1e-3, "the critic's Adam learning rate (Table 1)", low=0.0)
    minibatch_size: int = option(1024, "agent transitions per minibatch, rounded to whole env steps (RMAPPO: whole "
                                 "chunks; rmaddpg/rmatd3: per gradient step)", low=1)  # fmt: skip
    buffer_size: int = option(32000, "agent transitions per update = n_worlds x rollout steps x UAVs (Table 1: "
                              "32768)", low=1)  # fmt: skip
    ppo_epochs: int = option(5, "passes over each rollout", low=1)
    entropy_coef: float = option(0.005, "weight of the entropy bonus", low=0.0)
    value_loss_coef: float = option(1.0, "weight of the value loss", low=0.0)
    max_grad_norm: float = option(10.0, "each network's gradient is clipped to this norm", low=0.0)
    huber_delta: float = option(10.0, "the value loss's Huber delta (normalised returns)", low=0.0)
    value_clip: float = option(0.2, "clip of the value's change per update (normalised returns)", low=0.0)
    advantage_norm: bool = option(True, "normalise the advantages of each rollout")
    lr_schedule: str = option("constant", "constant (MAPPO's default, and ours: +3.8 points of validation success on "
                              "easy, +2.1 on hard against the decay, docs/TRAINING.md); curriculum: a linear decay to "
                              "5 % over the whole run; stage: the decay restarts in every stage (it starved the short "
                              "easy stage)", choices=LR_SCHEDULES)  # fmt: skip

    def __post_init__(self) -> None:
        check_options(self)


@dataclass
class MAPPOConfig:
    algo: str = option("ec-informappo", "the paper's method (edge-conditioned attention) or InforMAPPO (tied edges)",
                       choices=GRAPH_ALGORITHMS)  # fmt: skip
    ppo: PPOConfig = part(PPOConfig)
    world: TrainingWorldConfig = part(TrainingWorldConfig)
    # The graph actor and critic (Table 1)
    gnn_layers: int = option(2, "graph attention layers (Table 1)", low=1, high=64)
    hidden_dim: int = option(64, "hidden width of the actor and the critic (Table 1)", low=1, high=4096)
    attention_heads: int = option(1, "attention heads per layer: the paper's single head; more attend to several "
                                  "neighbours at once", low=1, high=64)  # fmt: skip
    k: int = option(24, "graph slots per agent (docs/WORLD.md: neighbourhood statistics of the hard scenario)", low=1)
    n_worlds: int = option(64, "worlds stepped in parallel (64 worlds x 100 steps x 5 UAVs = buffer_size)", low=1,
                           high=4096)  # fmt: skip
    init_log_std: float | None = option(None, "the actor's log std at the start: by default -0.5 for a fresh run and "
                                        "the loaded value for a fine-tune; a number sets it in either case")  # fmt: skip
    # How fast a run goes, not what it learns (a resumed run may change these): docs/TRAINING.md "Speed"
    torch_threads: int = option(1, "torch threads (1 trains as fast as 2 on a 2-core machine and leaves a core for a "
                                "second run)", low=1, high=256, speed=True)  # fmt: skip
    device: str = option("auto", "torch device: auto is CUDA when a GPU is present, else CPU (or cpu, cuda, cuda:N, "
                         "mps)", pattern=r"auto|cpu|cuda(:[0-9]+)?|mps", speed=True)  # fmt: skip
    compile: bool = option(False, "torch.compile the PPO minibatch (forward, losses, backward) and use the fused Adam: "
                           "faster after a compile of a minute or two at the start of a process; needs a C++ compiler "
                           "on CPU", speed=True)  # fmt: skip
    update_procs: int = option(1, "processes sharing each PPO update: 2 runs the critic's half in a second process "
                               "beside the actor's, the same update on two cores (CPU; train/parallel_update.py)",
                               choices=(1, 2), speed=True)  # fmt: skip
    rollout_procs: int = option(1, "processes stepping the rollout's worlds: 2 steps half of them in a second "
                                "process, the same numbers on two cores (sim_hil/parallel_world.py)", choices=(1, 2),
                                speed=True)  # fmt: skip
    # Fine-tuning: the training checkpoint whose actor, critic and value normaliser this run starts from (optimisers
    # and progress start fresh), and the env steps it had trained
    init_from: str = option("", "fine-tune: start from the actor, critic and value normaliser of a run's "
                            "checkpoint.pt", metavar="CHECKPOINT")  # fmt: skip
    init_env_steps: int = derived(0, "the env steps the init_from checkpoint had trained (set by --init-from)")

    def __post_init__(self) -> None:
        check_options(self)
        if self.rollout_procs == 2 and self.n_worlds < 2:
            raise SwarmnavError(f"rollout_procs 2 splits the worlds in halves: needs n_worlds >= 2, got {self.n_worlds}")

    @property
    def tied_edge(self) -> bool:
        return self.algo == "informappo"

    def rollout_steps(self, n_agents: int) -> int:
        return max(1, self.ppo.buffer_size // (self.n_worlds * n_agents))

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> MAPPOConfig:
        return saved_config(cls, data)


def saved_config(cls: type, data: dict):
    """The config a checkpoint stored, whichever build wrote it: the one place that maps older vocabularies.

    This build stores the parts nested (``{"ppo": {...}, "world": {...}}``); builds before them stored every field
    flat, under the same names; both open up to option names. Older still: ``anneal_lr`` before ``lr_schedule``,
    no ``collision_model`` before crash semantics (a graph run then trained in the fly-on world), no ``d_other``
    before it was an option (surface distances), the geodesic
    progress reward (gone), the stall memory (gone: ``stall_horizon_s`` 0 meant off), ``value_norm`` (never read: the
    value normaliser is always on)."""
    flat = flatten_saved(data)
    if "anneal_lr" in flat:
        flat["lr_schedule"] = "stage" if flat.pop("anneal_lr") else "constant"
    if cls is MAPPOConfig and "collision_model" not in flat:
        flat["collision_model"] = "fly-on"
    flat.setdefault("d_other", "surface")  # every run before the option measured between surfaces
    if flat.pop("progress_reward", "euclidean") != "euclidean":
        raise SwarmnavError(
            "this run trained with the geodesic progress reward, which swarmnav no longer has "
            "(measured no better than the paper's, docs/TRAINING.md)"
        )
    stall = flat.pop("stall_horizon_s", 0.0)
    if stall:
        raise SwarmnavError(STALL_MEMORY_GONE.format(stall))
    flat.pop("value_norm", None)
    if "flat_layout" in {f.name for f in fields(cls)}:
        flat.setdefault("flat_layout", "nearest")  # every baseline run before the typed layout
    return build(cls, **flat)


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
