"""The paper's Table 2 at its budget: the seven systems trained for 5M env steps each, then evaluated
(`swarmnav replicate`, resumable; `swarmnav table` then writes the table).

Each system is one run of 5M env steps, curricula inside those 5M:

| system | algorithm | training |
| --- | --- | --- |
| RMADDPG, RMATD3, RMAPPO, InforMAPPO, EC-InforMAPPO | as named | 5M on hard alone |
| EC-InforMAPPO-CL-3M-2M | ec-informappo | 3M medium, then 2M hard (the paper's words) |
| EC-InforMAPPO-CL | ec-informappo | easy 1M, medium 1.5M, hard 2.5M (`cl`; the paper gives no split) |

The paper trains its systems "for 5 million environment steps in each scenario"; one 5M run per system, trained on
hard and evaluated on all three scenarios, costs a third of that and asks more of each policy (the easier scenarios
are flown zero-shot). Each final actor is evaluated over 1000 episodes per scenario from seed 1,000,000 in the
paper's world, deterministic actions, with its system's name as the label; the actor and its three evaluation
JSONs are copied to ``policies/table2/<system>/``. A finished step is never repeated; an interrupted run resumes.

Table 2 is training seed 0. ``--seed S`` trains further seeds of the same systems (for example a second seed of the
EC-InforMAPPO / InforMAPPO pair): the run goes to ``<runs>/<system>-seed<S>``, the actor and its evaluations (the
same 1000 episodes from seed 1,000,000) to ``<out>/<system>-seed<S>``, labelled "<system> (seed S)", so that
`swarmnav table` lists each seed as its own row beside the paper's row of its system.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

from swarmnav.train.gate import run_swarmnav

TABLE2_ENV_STEPS = 5_000_000
EVALUATION_EPISODES = 1000
EVALUATION_SEED = 1_000_000
SCENARIOS = ("easy", "medium", "hard")


@dataclass(frozen=True)
class System:
    name: str
    algo: str
    curriculum: str  # curriculum_preset name; "none" trains on `scenario` alone
    scenario: str = "hard"

    @property
    def folder(self) -> str:
        return self.name.lower()

    def run_folder(self, seed: int = 0) -> str:
        """Where training seed ``seed`` of this system lives: seed 0 (Table 2) under the system's own name."""
        return self.folder if seed == 0 else f"{self.folder}-seed{seed}"

    def label(self, seed: int = 0) -> str:
        return self.name if seed == 0 else f"{self.name} (seed {seed})"

    @property
    def graph_actor(self) -> bool:
        return self.algo in ("ec-informappo", "informappo")


SYSTEMS = (
    System("EC-InforMAPPO-CL", "ec-informappo", "cl"),
    System("EC-InforMAPPO", "ec-informappo", "none"),
    System("InforMAPPO", "informappo", "none"),
    System("EC-InforMAPPO-CL-3M-2M", "ec-informappo", "cl-3m-2m"),
    System("RMAPPO", "rmappo", "none"),
    System("RMADDPG", "rmaddpg", "none"),
    System("RMATD3", "rmatd3", "none"),
)  # in the order they run: the shipped policy's recipe first, the slowest last


def train_system(runs: Path, system: System, env_steps: int = TABLE2_ENV_STEPS, fast: bool = True, seed: int = 0) -> Path:
    folder = runs / system.run_folder(seed)
    actor = folder / "actor.pt"
    if actor.exists():
        return actor
    args = ["train", "--algo", system.algo, "--curriculum", system.curriculum, "--scenario", system.scenario,
            "--steps", str(env_steps), "--seed", str(seed), "--out", str(folder), "--quiet"]  # fmt: skip
    if system.graph_actor and fast:  # both cores on one run (docs/TRAINING.md "Speed"); the baselines run on one
        args += ["--compile", "--update-procs", "2", "--rollout-procs", "2"]
    if (folder / "checkpoint.pt").exists():
        args.append("--resume")
    run_swarmnav(*args)
    return actor


def evaluate_system(runs: Path, shipped: Path, system: System, episodes: int = EVALUATION_EPISODES, seed: int = 0) -> None:
    """The three 1000-episode evaluations, and the actor with them under ``shipped``."""
    folder = shipped / system.run_folder(seed)
    folder.mkdir(parents=True, exist_ok=True)
    actor = runs / system.run_folder(seed) / "actor.pt"
    if not (folder / "actor.pt").exists():
        shutil.copy2(actor, folder / "actor.pt")
    for scenario in SCENARIOS:
        report = folder / f"eval_{scenario}.json"
        if not report.exists():
            run_swarmnav("eval", "--policy", str(folder / "actor.pt"), "--scenario", scenario, "--episodes",
                      str(episodes), "--seed", str(EVALUATION_SEED), "--label", system.label(seed), "--quiet",
                      "--json", str(report))  # fmt: skip


def replicate(
    runs: str | Path = "runs/table2", shipped: str | Path = "policies/table2", only: list[str] | None = None, *,
    env_steps: int = TABLE2_ENV_STEPS, episodes: int = EVALUATION_EPISODES, fast: bool = True, seed: int = 0,
) -> None:  # fmt: skip
    """Train and evaluate every system (or ``only`` those) with training seed ``seed``; env_steps, episodes and fast
    are for tests."""
    runs, shipped = Path(runs), Path(shipped)
    for system in SYSTEMS:
        if only and system.name not in only:
            continue
        train_system(runs, system, env_steps, fast, seed)
        evaluate_system(runs, shipped, system, episodes, seed)
