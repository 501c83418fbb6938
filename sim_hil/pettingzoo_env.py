"""The world as a PettingZoo ParallelEnv (one world), so other MARL libraries can train on it.

Agents are ``uav_0 .. uav_{N-1}``; each observation is the agent's graph as a dict of
arrays (self_features, node_features, edge_features, mask), actions are u in [-1, 1]^3.
Under the world's crash model (the default) a UAV that collides terminates at that step and leaves
``agents``, as PettingZoo's parallel API has agents leave; the others fly on. The episode ends for the
rest when every UAV has arrived or crashed (terminated) or at the time limit (truncated).
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from swarmnav.runtime.graph import DEFAULT_K, EDGE_DIM, NODE_DIM, SELF_DIM
from swarmnav.sim_hil.scenario import EVALUATION_SEED_START, WorldConfig, scenario_config
from swarmnav.sim_hil.world import BatchedWorld


class SwarmNavParallelEnv(ParallelEnv):
    metadata = {"name": "swarmnav_v1", "render_modes": []}

    def __init__(self, config: WorldConfig | None = None, k: int = DEFAULT_K) -> None:
        self.config = config or scenario_config("hard")
        self.k = k
        self.possible_agents = [f"uav_{i}" for i in range(self.config.n_uavs)]
        self.agents: list[str] = []
        self._world = BatchedWorld(self.config, 1, k=k)
        self._rng = np.random.default_rng()
        big = np.float32(1e3)
        self._obs_space = spaces.Dict(
            {
                "self_features": spaces.Box(-big, big, (SELF_DIM,), np.float32),
                "node_features": spaces.Box(-big, big, (k, NODE_DIM), np.float32),
                "edge_features": spaces.Box(-big, big, (k, EDGE_DIM), np.float32),
                "mask": spaces.MultiBinary(k),
            }
        )
        self._act_space = spaces.Box(-1.0, 1.0, (3,), np.float32)

    def observation_space(self, agent: str) -> spaces.Space:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Space:
        return self._act_space

    def _observations(self, graph) -> dict[str, dict[str, np.ndarray]]:
        return {
            agent: {
                "self_features": graph.self_features[0, i],
                "node_features": graph.node_features[0, i],
                "edge_features": graph.edge_features[0, i],
                "mask": graph.mask[0, i].astype(np.int8),
            }
            for i, agent in enumerate(self.possible_agents)
        }

    def reset(self, seed: int | None = None, options: dict | None = None):
        """``seed`` is the scenario seed (training seeds are below 1,000,000); None draws one."""
        if seed is None:
            seed = int(self._rng.integers(0, EVALUATION_SEED_START))
        self.agents = list(self.possible_agents)
        graph = self._world.reset([seed])
        return self._observations(graph), {a: {"scenario_seed": seed} for a in self.agents}

    def step(self, actions: dict[str, np.ndarray]):
        """Actions of the live agents (a crashed agent's, if given, are ignored)."""
        live = list(self.agents)
        u = np.stack([np.asarray(actions.get(a, np.zeros(3)), dtype=np.float64) for a in self.possible_agents])[None]
        result = self._world.step(u)
        ended = bool(result.done[0])
        early = ended and int(self._world.steps[0]) < self.config.max_steps
        # Without a seed source the world does not start a new episode by itself, so after the
        # last step its state (and this observation) is still the final state of this episode.
        alive = result.alive[0]
        index = {a: i for i, a in enumerate(self.possible_agents)}
        every = self._observations(result.graph)
        obs = {a: every[a] for a in live}
        rewards = {a: float(result.rewards[0, index[a]]) for a in live}
        terminations = {a: bool(not alive[index[a]]) or early for a in live}
        truncations = {a: ended and not terminations[a] for a in live}
        infos = {a: {} for a in live}
        if ended:
            episode = result.finished[0][1]
            for a in live:
                i = index[a]
                infos[a] = {"arrived": bool(episode.arrived[i]), "collisions": int(episode.collisions[i])}
        self.agents = [a for a in live if not (terminations[a] or truncations[a])]
        return obs, rewards, terminations, truncations, infos

    def close(self) -> None:
        self._world.close()
