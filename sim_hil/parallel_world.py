"""A batch of worlds stepped by two processes (`swarmnav train --rollout-procs 2`).

With the critic's update on the second core (train/parallel_update.py) the rollout was the part of a training
iteration left on one core, and most of it is the worlds: moving the UAVs' PyBullet bodies, the contact query,
the rewards, new scenarios and the graph build, all per world. ParallelWorld holds the first half of the batch
in a worker process and the second half in this one, each a BatchedWorld on its own PyBullet client placed at
its worlds' grid positions (BatchedWorld's first_world), and steps both at once.

What it computes is what one BatchedWorld of the whole batch computes, bit for bit (tests/test_world.py). The
one thing the halves share is where new episodes come from: a world whose episode ends gets its next scenario
seed from ``seed_source``, and one BatchedWorld asks for them in world order within a step. So both halves
park the worlds that finish (their BatchedWorlds have no seed source), this process then asks ``seed_source``
for every finished world in world order, the worker's first, and each half starts its new episodes and builds
its graph. Per step: one message each way to start the step, one each way for the new episodes and the graph;
actions and graphs go through shared memory, rewards and finished episodes (small) through the pipe.

state_dict() and load_state_dict() are those of the whole batch, so a training checkpoint is the same whichever
the number of processes, and a run can switch on resume. The worker is spawned; a script that trains with
rollout_procs 2 needs the usual ``if __name__ == "__main__":`` guard (the `swarmnav` command has it).
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable
from multiprocessing.shared_memory import SharedMemory

import numpy as np

from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.graph import DEFAULT_K, EDGE_DIM, NODE_DIM, SELF_DIM, NeighbourGraph
from swarmnav.sim_hil.scenario import WorldConfig, generate_scenario
from swarmnav.sim_hil.world import BatchedWorld, StepResult

_GRAPH_FIELDS = ("self_features", "node_features", "edge_features", "mask")


def _layout(n_worlds: int, n_uavs: int, k: int) -> dict[str, tuple[tuple[int, ...], str, int]]:
    """name -> (shape, dtype, byte offset) of the arrays the two processes share: the worker's actions and graph."""
    shapes = {
        "actions": ((n_worlds, n_uavs, 3), "float64"),
        "self_features": ((n_worlds, n_uavs, SELF_DIM), "float32"),
        "node_features": ((n_worlds, n_uavs, k, NODE_DIM), "float32"),
        "edge_features": ((n_worlds, n_uavs, k, EDGE_DIM), "float32"),
        "mask": ((n_worlds, n_uavs, k), "bool"),
        "alive": ((n_worlds, n_uavs), "bool"),
    }
    layout, offset = {}, 0
    for name, (shape, dtype) in shapes.items():
        layout[name] = (shape, dtype, offset)
        offset += -(-int(np.prod(shape)) * np.dtype(dtype).itemsize // 64) * 64  # 64-byte aligned
    return layout


def _views(shm: SharedMemory, layout: dict) -> dict[str, np.ndarray]:
    return {name: np.ndarray(shape, dtype, buffer=shm.buf, offset=off) for name, (shape, dtype, off) in layout.items()}


def _layout_size(layout: dict) -> int:
    return max(off + int(np.prod(shape)) * np.dtype(dtype).itemsize for shape, dtype, off in layout.values())


def stop_worker(conn, proc) -> None:
    """Ask a worker process to stop, wait for it (terminate it after 10 s) and close our end of its pipe."""
    try:
        conn.send(("stop",))
    except (BrokenPipeError, OSError):
        pass
    proc.join(timeout=10)
    if proc.is_alive():
        proc.terminate()
    conn.close()


def _world_worker(conn, config: WorldConfig, n_worlds: int, k: int, shm_name: str, layout: dict) -> None:
    """The worker's loop: its half of the batch (worlds 0 .. n_worlds - 1), stepped on request."""
    shm = SharedMemory(name=shm_name)
    shared = _views(shm, layout)
    world = BatchedWorld(config, n_worlds, k=k)  # no seed source: a finished world parks until "start"

    def publish_graph() -> None:
        graph = world.observe()
        for name in _GRAPH_FIELDS:
            shared[name][...] = getattr(graph, name)
        shared["alive"][...] = world.alive

    try:
        while True:
            message = conn.recv()
            op = message[0]
            if op == "stop":
                return
            if op == "step":
                result = world.step(shared["actions"], observe=False)
                conn.send(("stepped", result.rewards, result.done, result.finished))
                continue
            if op == "start":  # (world, seed) of each new episode, then the graph if asked
                for w, seed in message[1]:
                    world.load_scenario(w, generate_scenario(config, seed))
                if message[2]:
                    publish_graph()
                else:
                    shared["alive"][...] = world.alive
            elif op == "reset":
                world.reset(message[1])
                publish_graph()
            elif op == "observe":
                publish_graph()
            elif op == "state":
                conn.send(("state", world.state_dict()))
                continue
            elif op == "load_state":
                world.load_state_dict(message[1])
                shared["alive"][...] = world.alive
            else:
                raise ValueError(f"unknown request {op!r}")
            conn.send(("ok",))
    except (EOFError, ConnectionError, KeyboardInterrupt):  # the trainer went away: nothing to keep
        return
    except Exception as exc:  # noqa: BLE001 - reported to the trainer in one line
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        world.close()
        shared.clear()  # the views must go before the shared memory closes
        shm.close()


class ParallelWorld:
    """B worlds of one configuration, the first B // 2 stepped in a worker process, the rest in this one.

    The part of BatchedWorld's interface that the trainers use: reset, step, observe, state_dict,
    load_state_dict, close, n_worlds, config, k, seed_source."""

    def __init__(
        self,
        config: WorldConfig,
        n_worlds: int,
        *,
        k: int = DEFAULT_K,
        seed_source: Callable[[int], int | None] | None = None,
    ) -> None:
        if n_worlds < 2:
            raise ValueError(f"a ParallelWorld splits its worlds between two processes: needs at least 2, got {n_worlds}")
        self.config, self.n_worlds, self.k, self.seed_source = config, n_worlds, k, seed_source
        self.split = n_worlds // 2  # worlds [0, split) in the worker, [split, n_worlds) here
        layout = _layout(self.split, config.n_uavs, k)
        self._shm = SharedMemory(create=True, size=_layout_size(layout))
        self._shared = _views(self._shm, layout)
        self._local = BatchedWorld(config, n_worlds - self.split, k=k, first_world=self.split)
        ctx = mp.get_context("spawn")
        ours, theirs = ctx.Pipe()
        self._proc = ctx.Process(
            target=_world_worker, args=(theirs, config, self.split, k, self._shm.name, layout), daemon=True,
            name="swarmnav-world",
        )  # fmt: skip
        self._proc.start()
        theirs.close()
        self._conn = ours

    # -- the two processes ---------------------------------------------------------------------
    def _send(self, *message) -> None:
        try:
            self._conn.send(message)
        except (BrokenPipeError, ConnectionError, OSError):
            self._gone()

    def _recv(self, expected: str) -> tuple:
        try:
            reply = self._conn.recv()
        except (EOFError, ConnectionError, OSError):
            self._gone()
        if reply[0] == "error":
            raise SwarmnavError(f"world process failed: {reply[1]}")
        assert reply[0] == expected, reply[0]
        return reply

    def _gone(self) -> None:
        self._proc.join(timeout=5)
        raise SwarmnavError(f"world process exited (code {self._proc.exitcode}) in the middle of a step")

    def _graph(self, local: NeighbourGraph) -> NeighbourGraph:
        """The whole batch's graph: the worker's half (from shared memory, copied) and this process's."""
        return NeighbourGraph(*(np.concatenate([self._shared[name], getattr(local, name)]) for name in _GRAPH_FIELDS))

    # -- BatchedWorld's interface -------------------------------------------------------------------
    def reset(self, seeds: list[int] | np.ndarray) -> NeighbourGraph:
        """Start a fresh episode in every world; seeds[w] is world w's scenario seed."""
        if len(seeds) != self.n_worlds:
            raise ValueError(f"need {self.n_worlds} seeds, got {len(seeds)}")
        seeds = [int(s) for s in seeds]
        self._send("reset", seeds[: self.split])
        local = self._local.reset(seeds[self.split :])
        self._recv("ok")
        return self._graph(local)

    def observe(self) -> NeighbourGraph:
        self._send("observe")
        local = self._local.observe()
        self._recv("ok")
        return self._graph(local)

    def step(self, actions: np.ndarray, observe: bool = True) -> StepResult:
        """BatchedWorld.step over the whole batch, both halves at once."""
        s = self.split
        u = np.asarray(actions, dtype=np.float64).reshape((self.n_worlds, self.config.n_uavs, 3))
        if not np.isfinite(u).all():
            raise ValueError("actions contain NaN or inf")
        self._shared["actions"][...] = u[:s]
        self._send("step")
        local = self._local.step(u[s:], observe=False)
        _, rewards, done, finished = self._recv("stepped")
        finished = finished + [(s + w, result) for w, result in local.finished]
        # The next episodes' seeds, asked for in world order as one BatchedWorld asks for them.
        starts: list[tuple[int, int]] = []
        for w, _ in finished:
            seed = self.seed_source(w) if self.seed_source is not None else None
            if seed is not None:
                starts.append((w, int(seed)))
        self._send("start", [(w, seed) for w, seed in starts if w < s], observe)
        for w, seed in starts:
            if w >= s:
                self._local.load_scenario(w - s, generate_scenario(self.config, seed))
        graph = self._local.observe() if observe else None
        self._recv("ok")
        return StepResult(
            self._graph(graph) if observe else None,
            np.concatenate([rewards, local.rewards]),
            np.concatenate([done, local.done]),
            finished,
            self.alive,
        )

    @property
    def alive(self) -> np.ndarray:
        """(B, N) bool: BatchedWorld.alive of the whole batch (the worker's half as of its last reply)."""
        return np.concatenate([self._shared["alive"], self._local.alive])

    def state_dict(self) -> dict[str, np.ndarray]:
        """The whole batch's state, as BatchedWorld.state_dict writes it."""
        self._send("state")
        worker = self._recv("state")[1]
        local = self._local.state_dict()
        return {name: np.concatenate([worker[name], local[name]]) for name in local}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        for name, value in state.items():
            if len(value) != self.n_worlds:
                raise ValueError(f"world state {name} holds {len(value)} worlds, expected {self.n_worlds}")
        self._send("load_state", {name: value[: self.split] for name, value in state.items()})
        try:
            self._local.load_state_dict({name: value[self.split :] for name, value in state.items()})
        finally:
            self._recv("ok")  # the worker's answer, so that the next request gets its own

    def close(self) -> None:
        if self._conn is None:
            return
        stop_worker(self._conn, self._proc)
        self._conn = None
        self._local.close()
        self._shared.clear()
        self._shm.close()
        self._shm.unlink()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass
