"""The critic's half of every PPO update in a second process (`swarmnav train --update-procs 2`).

The update is two thirds of a training iteration and ran on one core. Within it the actor and the critic never
meet: the advantages are fixed before the epochs start, the actor's gradient comes only from the policy loss and
the entropy, the critic's only from the value loss, and each network has its own optimiser and its own gradient
clipping. So the two halves can run at the same time on different cores, each on the full minibatches in the same
order, and the result is the update of one process (tests/test_training.py checks it). The trainer's process
updates the actor; a worker process updates the critic, whose parameters live in shared memory so that the
trainer's next rollout sees them. Per update the trainer sends the minibatch order, the learning rate and (the
first time) the critic optimiser's state; the worker answers once, at the end, with its mean value loss and that
state, which the trainer keeps so that checkpoints and exact resume stay as they were. The update's buffer is
copied into shared memory once per update. The rollout stays in the trainer's process.

Splitting each minibatch between processes instead was measured first (docs/TRAINING.md "Decisions"): half a
minibatch costs well over half of a whole one here, and the processes had to meet at every minibatch.

The worker is spawned (PyTorch's advice for processes that use torch), so a script that trains with
update_procs 2 needs the usual ``if __name__ == "__main__":`` guard; the `swarmnav` command has it.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.multiprocessing as mp
from torch import nn

from swarmnav.runtime.errors import SwarmnavError
from swarmnav.sim_hil.parallel_world import stop_worker

# The buffer entries the critic's half reads, in the argument order of the value-loss function.
CRITIC_INPUTS = ("self_features", "node_features", "edge_features", "mask", "norm_old_values", "norm_returns", "alive")


def _critic_worker(conn, config, critic: nn.Module, value_loss_of: Callable) -> None:
    """The worker's loop: per update, the critic's epochs over the minibatches in the order it is sent."""
    torch.set_num_threads(config.torch_threads)
    if config.compile:
        import torch._inductor.config as inductor_config

        inductor_config.compile_threads = 1  # a daemonic process may not start a compile pool
    value_loss = value_loss_of(critic, config)
    opt = torch.optim.Adam(critic.parameters(), lr=config.ppo.critic_lr, eps=1e-5, fused=True if config.compile else None)
    data: dict[str, torch.Tensor] = {}
    try:
        while True:
            message = conn.recv()
            if message[0] == "stop":
                return
            if message[0] == "data":
                data = message[1]
                continue
            _, minibatches, n_agents, lr, opt_state = message
            if opt_state is not None:
                opt.load_state_dict(opt_state)
                for group in opt.param_groups:  # this process's kernel choice, as MAPPOTrainer.resume does
                    group["fused"] = opt.defaults["fused"]
            for group in opt.param_groups:
                group["lr"] = lr
            total = 0.0
            for idx in minibatches:
                idx = torch.from_numpy(idx)
                inputs = [data[name][idx].reshape((-1,) + data[name].shape[2:]) for name in CRITIC_INPUTS]
                loss = value_loss(*inputs, n_agents=n_agents)
                opt.zero_grad(set_to_none=True)
                (config.ppo.value_loss_coef * loss).backward()
                nn.utils.clip_grad_norm_(critic.parameters(), config.ppo.max_grad_norm)
                opt.step()
                total += float(loss.detach())
            conn.send(("ok", total / max(len(minibatches), 1), opt.state_dict()))
    except (EOFError, ConnectionError, KeyboardInterrupt):  # the trainer went away: nothing to keep
        return
    except Exception as exc:  # noqa: BLE001 - reported to the trainer in one line
        conn.send(("error", f"{type(exc).__name__}: {exc}", None))


class CriticProcess:
    """A worker process that runs the critic's half of a trainer's PPO updates.

    ``value_loss_of(critic, config)`` builds the value-loss function (compiled or not) in the worker; it must be a
    module-level function so that it can be sent to a spawned process."""

    def __init__(self, config, critic: nn.Module, value_loss_of: Callable) -> None:
        critic.share_memory()  # the worker's optimiser steps these tensors; the trainer's rollouts read them
        ctx = mp.get_context("spawn")
        ours, theirs = ctx.Pipe()
        self.proc = ctx.Process(
            target=_critic_worker, args=(theirs, config, critic, value_loss_of), daemon=True, name="swarmnav-critic"
        )
        self.proc.start()
        theirs.close()
        self.conn = ours
        self.shared: dict[str, torch.Tensor] = {}
        self.sent_state = False

    def start(self, data: dict[str, torch.Tensor], minibatches: list[torch.Tensor], n_agents: int, lr: float,
              opt_state: dict) -> None:  # fmt: skip
        """Begin the critic's half of an update: the update's tensors (copied into shared memory, sent when their
        shapes change), the minibatches' env-step indices in order, its learning rate, and the optimiser's state
        the first time (afterwards the worker's own is the current one)."""
        fresh = self.shared.keys() != data.keys() or any(self.shared[k].shape != v.shape for k, v in data.items())
        if fresh:
            self.shared = {k: torch.empty_like(v).share_memory_() for k, v in data.items()}
        for k, v in data.items():
            self.shared[k].copy_(v)
        state = None if self.sent_state else opt_state
        try:
            if fresh:
                self.conn.send(("data", self.shared))
            self.conn.send(("update", [idx.numpy().copy() for idx in minibatches], n_agents, lr, state))
        except (BrokenPipeError, ConnectionError):
            self._gone()
        self.sent_state = True

    def finish(self) -> tuple[float, dict]:
        """Wait for the critic's half: (mean value loss over the minibatches, the critic optimiser's state)."""
        try:
            status, payload, state = self.conn.recv()
        except (EOFError, ConnectionError):
            self._gone()
        if status != "ok":
            raise SwarmnavError(f"critic update process failed: {payload}")
        return payload, state

    def _gone(self) -> None:
        self.proc.join(timeout=5)
        raise SwarmnavError(f"critic update process exited (code {self.proc.exitcode}) in the middle of an update")

    def close(self) -> None:
        stop_worker(self.conn, self.proc)
