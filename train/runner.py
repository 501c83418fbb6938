"""What every trainer shares: its set-up, the loop over the curriculum, progress.csv rows, run files.

`CurriculumTrainerBase` is the common part of MAPPOTrainer (train/mappo.py), RMAPPOTrainer and
OffPolicyTrainer: config, seeds and RNGs, progress, the worlds of the current stage, and `train()`,
which runs `train_over_curriculum` for any trainer that can `iterate()` (collect env steps, update,
return statistics): stages, the log row per iteration (MAPPO's columns, then the algorithm's own),
TensorBoard, a checkpoint every few iterations and at each stage end, an actor file per stage and
at the end.

Run files of the recurrent baselines have their own kinds, so the graph-actor tools (export,
distil, `MAPPOTrainer.resume`) refuse them with one line instead of misreading them.
"""

from __future__ import annotations

import csv
import dataclasses
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from swarmnav.runtime.graph import GRAPH_SCHEMA_VERSION, NeighbourGraph
from swarmnav.sim_hil.metrics import EpisodeResult, summarise
from swarmnav.sim_hil.parallel_world import ParallelWorld
from swarmnav.sim_hil.scenario import DEFAULT_PLACEMENT, EVALUATION_SEED_START, LEGACY_PLACEMENT, WorldConfig, scenario_config
from swarmnav.sim_hil.world import BatchedWorld
from swarmnav.train.checkpoint import read_payload, refuse_stall_memory, save_atomic
from swarmnav.train.config import Curriculum, Stage

RECURRENT_ACTOR_KIND = "swarmnav.recurrent_actor"
RECURRENT_TRAINING_KIND = "swarmnav.recurrent_training_checkpoint"
# MAPPOTrainer's progress columns, in its order; an algorithm's own statistics follow them.
PROGRESS_COLUMNS = (
    "env_steps", "stage", "scenario", "episodes", "mean_return", "success_rate", "collision_rate", "env_steps_per_s",
    "policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction", "action_std",
)  # fmt: skip


@dataclass
class Progress:
    env_steps: int = 0  # over the whole curriculum
    stage: int = 0
    stage_env_steps: int = 0
    updates: int = 0


def torch_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def append_csv_row(path: Path, row: dict) -> None:
    new = not path.exists()
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(row))
        if new:
            writer.writeheader()
        writer.writerow(row)


def truncate_log(path: Path, env_steps: int) -> int:
    """Drop the rows of progress.csv past ``env_steps``: what a run logged after its last checkpoint before it
    was interrupted, and will log again when it resumes from that checkpoint. Returns the rows dropped."""
    if not path.exists():
        return 0
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        return 0
    kept = [rows[0]] + [r for r in rows[1:] if r and int(r[0]) <= env_steps]
    dropped = len(rows) - len(kept)
    if dropped:
        tmp = path.with_suffix(".csv.tmp")
        with tmp.open("w", newline="") as f:
            csv.writer(f).writerows(kept)
        tmp.replace(path)
    return dropped


def open_tensorboard(out_dir: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is optional; the CSV log always exists
        return None
    return SummaryWriter(str(out_dir / "tb"))


class CurriculumTrainer(Protocol):
    curriculum: Curriculum
    progress: Progress
    out_dir: Path
    checkpoint_every_updates: int
    recent: list[EpisodeResult]

    def iterate(self) -> tuple[int, dict[str, float]]:
        """Collect env steps in the current stage (opening its worlds if needed) and learn from them."""

    def end_stage(self) -> None:
        """Close the stage's worlds; the next iterate() opens the next stage's."""

    def save_checkpoint(self, path: Path | None = None) -> Path: ...

    def save_actor(self, path: Path) -> Path: ...


def train_over_curriculum(trainer: CurriculumTrainer, max_env_steps: int | None = None, progress_bar: bool = True) -> Path:
    """Train until the curriculum ends (or ``max_env_steps`` in total); returns the final actor file."""
    out_dir, curriculum, progress = trainer.out_dir, trainer.curriculum, trainer.progress
    out_dir.mkdir(parents=True, exist_ok=True)
    stop_at = curriculum.total_env_steps if max_env_steps is None else max_env_steps
    log_path = out_dir / "progress.csv"
    truncate_log(log_path, progress.env_steps)  # a resumed run logs again what it logged after its checkpoint
    writer = open_tensorboard(out_dir)
    bar = None
    if progress_bar:
        from tqdm import tqdm

        bar = tqdm(total=stop_at, initial=progress.env_steps, unit="step", dynamic_ncols=True)
    try:
        while progress.env_steps < stop_at and progress.stage < len(curriculum.stages):
            stage = curriculum.stages[progress.stage]
            t0 = time.perf_counter()
            env_steps, stats = trainer.iterate()
            elapsed = time.perf_counter() - t0
            progress.env_steps += env_steps
            progress.stage_env_steps += env_steps
            progress.updates += 1
            row = progress_row(trainer, stage.scenario, stats, env_steps / elapsed)
            append_csv_row(log_path, row)
            if writer is not None:
                for key, value in row.items():
                    if isinstance(value, (int, float)) and key != "env_steps":
                        writer.add_scalar(key, value, row["env_steps"])
            if bar is not None:
                bar.update(env_steps)
                bar.set_postfix(stage=stage.scenario, sps=f"{row['env_steps_per_s']:.0f}",
                                ret=f"{row['mean_return']:.1f}", succ=f"{row['success_rate']:.1f}%")  # fmt: skip
            if progress.stage_env_steps >= stage.env_steps:
                trainer.save_actor(out_dir / f"actor_stage{progress.stage}_{stage.scenario}.pt")
                progress.stage += 1
                progress.stage_env_steps = 0
                trainer.end_stage()
                trainer.save_checkpoint()
            elif progress.updates % trainer.checkpoint_every_updates == 0:
                trainer.save_checkpoint()
        trainer.save_checkpoint()
        return trainer.save_actor(out_dir / "actor.pt")
    finally:
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.close()


class CurriculumTrainerBase:
    """Set-up, worlds and loop of every trainer; a subclass builds its networks after ``super().__init__``
    (the torch seed is set here first) and adds iterate(), save_actor(), save_checkpoint() and resume().

    RNGs: ``seed_rng`` draws the training scenario seeds, ``action_rng`` (seed + 1) the actions; both
    and torch's own are in every checkpoint (common_checkpoint) so that a resumed run continues exactly.
    """

    def __init__(
        self, config, curriculum: Curriculum, seed: int, out_dir: str | Path, *, n_uavs: int | None,
        checkpoint_every_updates: int, placement: str = DEFAULT_PLACEMENT,
    ) -> None:  # fmt: skip
        self.config = config
        self.curriculum = curriculum
        self.seed = seed
        self.out_dir = Path(out_dir)
        self.n_uavs = n_uavs
        self.placement = placement  # the worlds' obstacle placement (WorldConfig.obstacle_placement)
        self.checkpoint_every_updates = checkpoint_every_updates
        torch.set_num_threads(config.torch_threads)
        torch.manual_seed(seed)
        self.device = torch_device(config.device)
        self.progress = Progress()
        self.seed_rng = np.random.default_rng(seed)
        # the training scenarios' seeds (replay_failed replays failed ones)
        self.seeds = TrainingSeeds(self.seed_rng, config.world.replay_failed)
        self.action_rng = torch.Generator().manual_seed(seed + 1)
        self.world: BatchedWorld | ParallelWorld | None = None
        self.graph: NeighbourGraph | None = None
        self.recent: list[EpisodeResult] = []

    @property
    def rollout_procs(self) -> int:
        """Processes that step the training worlds: one here; a trainer whose config has rollout_procs overrides it."""
        return 1

    def world_config(self, stage: int) -> WorldConfig:
        """The stage's scenario in the world and reward of the config's TrainingWorldConfig (every algorithm has one)."""
        config = scenario_config(self.curriculum.stages[stage].scenario, uavs=self.n_uavs, placement=self.placement)
        world = self.config.world
        return dataclasses.replace(
            config, collision_reward=world.collision_reward,
            collision_model=world.collision_model, boundary=world.boundary, d_other=world.d_other,
        )  # fmt: skip

    def _open_stage(self, stage: int) -> None:
        """Fresh worlds of ``stage``, each on a new training scenario."""
        if self.world is not None:
            self.world.close()
        self.world, self.graph = open_training_world(
            self.world_config(stage), self.config.n_worlds, self.config.k, self.seeds, self.rollout_procs
        )

    def end_stage(self) -> None:
        if self.world is not None:
            self.world.close()
        self.world, self.graph = None, None

    def train(self, max_env_steps: int | None = None, progress_bar: bool = True) -> Path:
        """Train until the curriculum ends (or until ``max_env_steps`` in total); returns the actor path."""
        return train_over_curriculum(self, max_env_steps, progress_bar)

    def close(self) -> None:
        if self.world is not None:
            self.world.close()


class RecurrentCurriculumTrainer(CurriculumTrainerBase):
    """The recurrent baselines (RMAPPO, RMADDPG, RMATD3): flat observations of ``obs_dim``, GRU memory
    (``_reset_memory``, zeroed whenever a stage's worlds open), their own actor-file kind."""

    obs_dim: int
    actor: torch.nn.Module

    def _reset_memory(self) -> None:
        raise NotImplementedError

    def _open_stage(self, stage: int) -> None:
        super()._open_stage(stage)
        self._reset_memory()

    def save_actor(self, path: Path) -> Path:
        stage = min(self.progress.stage, len(self.curriculum.stages) - 1)
        return save_actor_file(
            self.actor, self.config, self.world_config(stage), self.obs_dim, path,
            trained_env_steps=self.progress.env_steps, curriculum=self.curriculum.name, seed=self.seed,
        )  # fmt: skip


def progress_row(trainer: CurriculumTrainer, scenario: str, stats: dict[str, float], env_steps_per_s: float) -> dict:
    """One progress.csv row: MAPPOTrainer's columns (NaN where the algorithm has no such figure), then the rest."""
    recent, trainer.recent = trainer.recent, []
    metrics = summarise(recent) if recent else {}
    stats = dict(stats)
    row = {
        "env_steps": trainer.progress.env_steps,
        "stage": trainer.progress.stage,
        "scenario": scenario,
        "episodes": len(recent),
        "mean_return": metrics.get("average_return", float("nan")),
        "success_rate": metrics.get("success_rate", float("nan")),
        "collision_rate": metrics.get("collision_rate", float("nan")),
        "env_steps_per_s": env_steps_per_s,
    }
    row.update({name: stats.pop(name, float("nan")) for name in PROGRESS_COLUMNS[len(row) :]})
    row.update(stats)
    return row


# -- worlds ------------------------------------------------------------------------------------
class TrainingSeeds:
    """The scenario seed of each new training episode (a BatchedWorld seed_source): a fresh draw below the
    evaluation seeds or, with probability ``replay``, a training scenario in which some UAV recently failed
    (collided or timed out), as Prioritized Level Replay (Jiang et al., 2021) revisits the levels with the most
    left to learn. A replayed seed leaves the pool and comes back only if it fails again; the pool keeps the
    ``capacity`` newest failures. With ``replay`` 0 (the default) the seeds are exactly those of the plain draw."""

    def __init__(self, rng: np.random.Generator, replay: float = 0.0, capacity: int = 1024) -> None:
        self.rng, self.replay, self.capacity = rng, replay, capacity
        self.pool: list[int] = []

    def __call__(self, _world: int = 0) -> int:
        if self.replay and self.pool and self.rng.random() < self.replay:
            return self.pool.pop(int(self.rng.integers(len(self.pool))))
        return int(self.rng.integers(0, EVALUATION_SEED_START))

    def record(self, results: Iterable[EpisodeResult]) -> None:
        """Remember the seeds of finished episodes in which some UAV did not succeed."""
        if not self.replay:
            return
        self.pool.extend(r.seed for r in results if not r.success.all())
        del self.pool[: max(0, len(self.pool) - self.capacity)]


def training_world(config: WorldConfig, n_worlds: int, k: int, seeds: Callable[[int], int], procs: int = 1):
    """The batch of training worlds: one BatchedWorld, or with ``procs`` 2 a ParallelWorld (half of the worlds
    in a worker process; the same numbers)."""
    if procs == 1:
        return BatchedWorld(config, n_worlds, k=k, seed_source=seeds)
    return ParallelWorld(config, n_worlds, k=k, seed_source=seeds)


def open_training_world(
    config: WorldConfig, n_worlds: int, k: int, seeds: Callable[[int], int], procs: int = 1
) -> tuple[BatchedWorld | ParallelWorld, NeighbourGraph]:
    world = training_world(config, n_worlds, k, seeds, procs)
    return world, world.reset([seeds(w) for w in range(n_worlds)])


# -- run files ---------------------------------------------------------------------------------
def recurrent_actor_payload(actor: torch.nn.Module, config, world: WorldConfig, obs_dim: int, **meta) -> dict:
    return {
        "kind": RECURRENT_ACTOR_KIND,
        "schema": GRAPH_SCHEMA_VERSION,
        "algo": config.algo,
        "hidden_dim": config.hidden_dim,
        "k": config.k,
        "flat_layout": config.flat_layout,
        **({"action_squash": config.action_squash, "recurrence": config.recurrence} if config.algo == "rmappo" else {}),
        "obs_dim": obs_dim,
        "world": dataclasses.asdict(world),
        "actor": {k: v.detach().cpu() for k, v in actor.state_dict().items()},
        **meta,
    }


def save_actor_file(actor: torch.nn.Module, config, world: WorldConfig, obs_dim: int, path: Path, **meta) -> Path:
    save_atomic(recurrent_actor_payload(actor, config, world, obs_dim, **meta), path)
    return path


def load_run_file(path: str | Path, kind: str | None = None) -> dict:
    """A recurrent actor file or training checkpoint, refused with one line if it is anything else."""
    kinds = (kind,) if kind else (RECURRENT_ACTOR_KIND, RECURRENT_TRAINING_KIND)
    return read_payload(path, kinds, f"not a {' or '.join(kinds)} file")


def checkpoint_algo(path: str | Path) -> str | None:
    """The algorithm that wrote a swarmnav .pt file (actor or training checkpoint), None if it is not one.

    Memory-mapped, so peeking at a large off-policy checkpoint reads little of it."""
    try:
        payload = torch.load(path, map_location="cpu", weights_only=False, mmap=True)
    except Exception:
        return None
    if not isinstance(payload, dict):
        return None
    if "algo" in payload:
        return payload["algo"]
    return (payload.get("config") or {}).get("algo")


def checkpoint_run(path: str | Path) -> dict:
    """A training checkpoint's whole payload, memory-mapped as in checkpoint_algo: its run's shape (algo, curriculum,
    seed, n_uavs, placement) is read without loading its networks and buffers."""
    return torch.load(path, map_location="cpu", weights_only=False, mmap=True)


def checkpoint_config(path: str | Path) -> dict:
    """The config dict a training checkpoint stored (memory-mapped, as checkpoint_algo)."""
    payload = torch.load(path, map_location="cpu", weights_only=False, mmap=True)
    refuse_stall_memory(path, payload)
    return payload["config"]


def common_checkpoint(trainer: CurriculumTrainerBase, kind: str = RECURRENT_TRAINING_KIND) -> dict:
    """The fields every training checkpoint has (the trainer adds its networks and buffers)."""
    config = trainer.config
    return {
        "kind": kind,
        "schema": GRAPH_SCHEMA_VERSION,
        "algo": config.algo,
        "config": config.to_dict(),
        "curriculum": [(s.scenario, s.env_steps) for s in trainer.curriculum.stages],
        "curriculum_name": trainer.curriculum.name,
        "seed": trainer.seed,
        "n_uavs": trainer.n_uavs,
        "placement": trainer.placement,
        "progress": vars(trainer.progress).copy(),
        "seed_rng": trainer.seed_rng.bit_generator.state,
        "replay_pool": list(trainer.seeds.pool),
        "action_rng": trainer.action_rng.get_state(),
        "torch_rng": torch.get_rng_state(),
        "world": None if trainer.world is None else trainer.world.state_dict(),
    }


def curriculum_of(ckpt: dict) -> Curriculum:
    return Curriculum(ckpt["curriculum_name"], tuple(Stage(s, n) for s, n in ckpt["curriculum"]))


def placement_of(ckpt: dict) -> str:
    """The obstacle placement a training checkpoint's worlds use (checkpoints written before it existed: separated)."""
    return ckpt.get("placement", LEGACY_PLACEMENT)


def restore_common(trainer, ckpt: dict) -> None:
    """Progress, every RNG and the worlds mid-episode, from a checkpoint written by common_checkpoint."""
    trainer.progress = Progress(**ckpt["progress"])
    trainer.seed_rng.bit_generator.state = ckpt["seed_rng"]
    trainer.seeds.pool = list(ckpt.get("replay_pool", []))
    trainer.action_rng.set_state(ckpt["action_rng"])
    torch.set_rng_state(ckpt["torch_rng"])
    if ckpt["world"] is not None and trainer.progress.stage < len(trainer.curriculum.stages):
        config = trainer.world_config(trainer.progress.stage)
        trainer.world = training_world(config, trainer.config.n_worlds, trainer.config.k, trainer.seeds, trainer.rollout_procs)
        trainer.world.load_state_dict(ckpt["world"])
        trainer.graph = trainer.world.observe()
