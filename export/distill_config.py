"""The options of `swarmnav distill` (export/distill.py), without torch: the command line is generated from them."""

from __future__ import annotations

from dataclasses import dataclass

from swarmnav.runtime.errors import SwarmnavError
from swarmnav.train.options import check_options, option

SCENARIOS = ("easy", "medium", "hard")
PLACEMENTS = ("box", "separated", "uniform")  # sim_hil.scenario.OBSTACLE_PLACEMENTS (that module imports numpy)
MAX_SEED = 2**63 - 1  # swarmnav.args.MAX_SEED


@dataclass
class DistillConfig:
    hidden_dim: int = option(20, "the student's hidden width (the teacher's: 64); 2 layers at 20 cost 23 % of the "
                             "64-wide teacher's FLOPs (goal: at most 25 %)", low=1, high=4096)  # fmt: skip
    gnn_layers: int = option(2, "the student's graph attention layers", low=1, high=64)
    attention_heads: int = option(1, "the student's attention heads per layer", low=1, high=64)
    steps: int = option(300_000, "env steps flown over all rounds", low=1, high=10**12)
    rounds: int = option(10, "DAgger rounds the steps are split over, each flying the latest student (10 beat 6 for "
                         "the 20M teacher on validation episodes, docs/EXPORT.md)", low=1, high=100_000)  # fmt: skip
    n_worlds: int = option(16, "worlds flown per scenario", low=1, high=4096)
    epochs_per_round: int = option(4, "passes over everything labelled so far after each round", low=1, high=10_000)
    minibatch_size: int = option(2048, "labelled observations per gradient step", low=1)
    lr: float = option(2e-3, "the student's Adam learning rate", low=0.0, high=1.0)
    seed: int = option(0, "seed of the student's weights and of the worlds flown", low=0, high=MAX_SEED)
    placement: str | None = option(None, "obstacle placement of the worlds flown; unset: the teacher's",
                                   choices=PLACEMENTS)  # fmt: skip
    shield: str = option("off", "cbf: the teacher's labels are its actions through the runtime's safety shield "
                         "(docs/FLIGHT.md), so the student learns what the shielded teacher flies; off: the teacher's "
                         "own", choices=("off", "cbf"))  # fmt: skip
    student_init: str = option("fresh", "teacher: the student starts as a copy of the teacher (its shape: "
                               "--hidden-dim, --gnn-layers and --attention-heads as the teacher's); fresh: new "
                               "weights", choices=("fresh", "teacher"))  # fmt: skip

    def __post_init__(self) -> None:
        check_options(self)
        if self.steps < self.rounds * self.worlds_per_step:
            raise SwarmnavError(f"{self.steps:,} distillation steps cannot fill {self.rounds} rounds of "
                                f"{self.worlds_per_step} worlds (all scenarios)")  # fmt: skip

    @property
    def worlds_per_step(self) -> int:
        return self.n_worlds * len(SCENARIOS)
