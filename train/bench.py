"""`swarmnav bench train`: end-to-end training throughput (rollouts and updates together)."""

from __future__ import annotations

import tempfile
import time

from swarmnav.train.config import MAPPOConfig, curriculum_preset
from swarmnav.train.mappo import MAPPOTrainer


def bench_train(algo: str = "ec-informappo", seconds: float = 60.0, scenario: str = "hard") -> dict:
    """Run whole updates (rollout + PPO epochs) on `scenario` for about `seconds` and time them.

    The first update is a warm-up and is not counted.
    """
    config = MAPPOConfig(algo=algo)
    with tempfile.TemporaryDirectory() as tmp:
        trainer = MAPPOTrainer(config, curriculum_preset("none", scenario, 10**9), seed=0, out_dir=tmp)
        try:
            trainer._open_stage(0)
            rollout_s, update_s, env_steps, updates = 0.0, 0.0, 0, 0
            t_end = None
            while True:
                t0 = time.perf_counter()
                buf = trainer._rollout()
                t1 = time.perf_counter()
                trainer._update(buf, 1.0)
                t2 = time.perf_counter()
                if t_end is None:  # warm-up
                    t_end = t2 + seconds
                    continue
                rollout_s += t1 - t0
                update_s += t2 - t1
                env_steps += buf["rewards"].shape[0] * trainer.world.n_worlds
                updates += 1
                if t2 >= t_end:
                    break
        finally:
            trainer.close()
    rate = env_steps / (rollout_s + update_s)
    return {
        "algo": algo,
        "scenario": scenario,
        "updates": updates,
        "env_steps": env_steps,
        "env_steps_per_s": rate,
        "rollout_s": rollout_s,
        "update_s": update_s,
        "rollout_env_steps_per_s": env_steps / rollout_s,
        "projected_5m_min": 5_000_000 / rate / 60,
        "torch_threads": config.torch_threads,
        "n_worlds": config.n_worlds,
        "ppo_epochs": config.ppo_epochs,
    }
