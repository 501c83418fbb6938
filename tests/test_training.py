"""Training: checkpoints, exact resume, curriculum transfer, and a real learning check."""

import dataclasses
import re

import numpy as np
import pytest
import torch

from swarmnav.runtime.errors import SwarmnavError
from swarmnav.sim_hil.evaluate import evaluate
from swarmnav.sim_hil.metrics import EpisodeResult
from swarmnav.sim_hil.scenario import EVALUATION_SEED_START, scenario_config
from swarmnav.train import runner as runner_module
from swarmnav.train.checkpoint import actor_file_from_checkpoint, load_actor, load_checkpoint
from swarmnav.train.config import Curriculum, MAPPOConfig, Stage, curriculum_preset
from swarmnav.train.mappo import MAPPOTrainer
from swarmnav.train.options import build, flat_options
from swarmnav.train.policy import TorchPolicy
from swarmnav.train.runner import TrainingSeeds

SMALL = dict(n_worlds=4, buffer_size=4 * 10 * 5, minibatch_size=100, ppo_epochs=2)
PER_UPDATE = 4 * 10  # env steps per update with SMALL


def small_trainer(out, curriculum=None, seed=0, **kw):
    curriculum = curriculum or Curriculum("test", (Stage("easy", 10 * PER_UPDATE),))
    return MAPPOTrainer(build(MAPPOConfig, **{**SMALL, **kw}), curriculum, seed, out)


def params(module):
    return {k: v.clone() for k, v in module.state_dict().items()}


def assert_same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)


def test_curriculum_presets():
    cl = curriculum_preset("cl")
    assert [s.scenario for s in cl.stages] == ["easy", "medium", "hard"] and cl.total_env_steps == 5_000_000
    assert [(s.scenario, s.env_steps) for s in curriculum_preset("cl-3m-2m").stages] == [("medium", 3_000_000),
                                                                                          ("hard", 2_000_000)]  # fmt: skip
    assert [(s.scenario, s.env_steps) for s in curriculum_preset("none", "medium").stages] == [("medium", 5_000_000)]
    with pytest.raises(SwarmnavError):
        curriculum_preset("backwards")


def test_checkpoint_round_trip(tmp_path):
    t = small_trainer(tmp_path)
    t.train(max_env_steps=PER_UPDATE, progress_bar=False)
    actor_path = t.save_actor(tmp_path / "a.pt")
    actor, meta = load_actor(actor_path)
    assert_same(params(actor), params(t.actor))
    assert meta["algo"] == "ec-informappo" and meta["k"] == 24 and meta["trained_env_steps"] == PER_UPDATE
    # the training checkpoint holds the same actor
    actor2, _ = load_actor(tmp_path / "checkpoint.pt")
    assert_same(params(actor2), params(t.actor))
    # and an actor file made from the checkpoint (a snapshot of a run still training) is the same actor file
    snapshot, snapshot_meta = load_actor(actor_file_from_checkpoint(tmp_path / "checkpoint.pt", tmp_path / "s.pt"))
    assert_same(params(snapshot), params(t.actor))
    assert {k: v for k, v in snapshot_meta.items() if k != "kind"} == {k: v for k, v in meta.items() if k != "kind"}
    with pytest.raises(SwarmnavError, match="expected a swarmnav.training_checkpoint"):
        actor_file_from_checkpoint(actor_path, tmp_path / "s2.pt")
    t.close()


@pytest.mark.parametrize("replay_failed", [0.0, 0.5])
def test_resume_continues_exactly(tmp_path, monkeypatch, replay_failed):
    if replay_failed:  # episodes of 7 steps, so that failed scenarios are replayed within the run (and across resume)
        short = lambda *a, **kw: dataclasses.replace(scenario_config(*a, **kw), max_steps=7)  # noqa: E731
        monkeypatch.setattr(runner_module, "scenario_config", short)
    straight = small_trainer(tmp_path / "straight", replay_failed=replay_failed)
    straight.train(max_env_steps=3 * PER_UPDATE, progress_bar=False)
    interrupted = small_trainer(tmp_path / "resumed", replay_failed=replay_failed)
    interrupted.train(max_env_steps=PER_UPDATE, progress_bar=False)
    interrupted.close()
    log = tmp_path / "resumed" / "progress.csv"
    with log.open("a") as f:  # a row logged after the checkpoint by a run that was then killed
        f.write(f"{2 * PER_UPDATE}" + ",0" * (len(log.read_text().splitlines()[0].split(",")) - 1) + "\n")
    resumed = MAPPOTrainer.resume(tmp_path / "resumed")
    assert resumed.progress.env_steps == PER_UPDATE
    resumed.train(max_env_steps=3 * PER_UPDATE, progress_bar=False)
    assert_same(params(resumed.actor), params(straight.actor))
    assert_same(params(resumed.critic), params(straight.critic))
    steps = [[row.split(",")[0] for row in f.read_text().splitlines()[1:]] for f in (log, tmp_path / "straight" / "progress.csv")]
    assert steps[0] == steps[1] == [str(n * PER_UPDATE) for n in (1, 2, 3)]  # the stale row is gone, none doubled
    assert resumed.seeds.pool == straight.seeds.pool and (len(straight.seeds.pool) > 0) == (replay_failed > 0)
    straight.close()
    resumed.close()


def test_worlds_stepped_by_two_processes_train_what_one_process_trains(tmp_path, monkeypatch):
    """`--rollout-procs 2` (half of the worlds in a worker process, sim_hil/parallel_world.py): the same networks
    bit for bit as one process over three updates, across a resume, with failed scenarios replayed (7-step episodes,
    so that many end at once and the order of their new seeds matters)."""
    from swarmnav.sim_hil.parallel_world import ParallelWorld

    short = lambda *a, **kw: dataclasses.replace(scenario_config(*a, **kw), max_steps=7)  # noqa: E731
    monkeypatch.setattr(runner_module, "scenario_config", short)
    one = small_trainer(tmp_path / "one", replay_failed=0.5)
    one.train(max_env_steps=3 * PER_UPDATE, progress_bar=False)
    two = small_trainer(tmp_path / "two", replay_failed=0.5, rollout_procs=2)
    two.train(max_env_steps=PER_UPDATE, progress_bar=False)
    assert isinstance(two.world, ParallelWorld)
    two.close()
    resumed = MAPPOTrainer.resume(tmp_path / "two")
    assert isinstance(resumed.world, ParallelWorld) and resumed.config.rollout_procs == 2
    resumed.train(max_env_steps=3 * PER_UPDATE, progress_bar=False)
    assert_same(params(resumed.actor), params(one.actor))
    assert_same(params(resumed.critic), params(one.critic))
    assert resumed.seeds.pool == one.seeds.pool and len(one.seeds.pool) > 0
    for trainer in (one, resumed):
        trainer.close()


@pytest.mark.parametrize("world", [dict(collision_model="fly-on"), dict(boundary="stop", d_other="centre")])
def test_the_training_worlds_options_reach_its_worlds_and_survive_a_resume(tmp_path, world):
    """`--collision-model ... --boundary ... --d-other ...` (the gate's arms) are the worlds a run trains in, and
    the worlds it trains in after a resume; the actor file records them."""
    t = small_trainer(tmp_path, **world)
    t.train(max_env_steps=PER_UPDATE, progress_bar=False)
    for key, value in world.items():
        assert getattr(t.world.config, key) == value
    t.close()
    resumed = MAPPOTrainer.resume(tmp_path)
    for key, value in world.items():
        assert getattr(resumed.config.world, key) == value and getattr(resumed.world.config, key) == value
    resumed.train(progress_bar=False)
    _, meta = load_actor(tmp_path / "actor.pt")
    assert all(meta["world"][key] == value for key, value in world.items())
    resumed.close()


def test_a_run_written_before_crash_semantics_resumes_in_the_fly_on_world():
    config = flat_options(build(MAPPOConfig, **SMALL))  # the flat dict of the builds before the config's parts
    config.pop("collision_model")
    assert MAPPOConfig.from_dict(config).world.collision_model == "fly-on"
    with pytest.raises(SwarmnavError, match="geodesic progress reward"):
        MAPPOConfig.from_dict({**config, "progress_reward": "geodesic"})


def test_a_curriculum_stage_starts_from_the_previous_stages_weights(tmp_path):
    curriculum = Curriculum("two", (Stage("easy", PER_UPDATE), Stage("medium", PER_UPDATE)))
    t = small_trainer(tmp_path, curriculum)
    t.train(max_env_steps=PER_UPDATE, progress_bar=False)  # exactly stage 0
    end_of_stage0 = params(t.actor)
    stage0_file, _ = load_actor(tmp_path / "actor_stage0_easy.pt")
    assert_same(params(stage0_file), end_of_stage0)
    t.close()
    resumed = MAPPOTrainer.resume(tmp_path)
    assert resumed.progress.stage == 1
    assert_same(params(resumed.actor), end_of_stage0)
    resumed.train(progress_bar=False)
    assert resumed.world_config(1).n_obstacles == 30
    final, meta = load_actor(tmp_path / "actor.pt")
    assert meta["world"]["scenario"] == "medium"
    assert not torch.equal(final.encoder.embed.weight, stage0_file.encoder.embed.weight)
    resumed.close()


def test_bad_checkpoints_are_refused_with_one_line(tmp_path):
    bogus = tmp_path / "x.pt"
    torch.save({"hello": 1}, bogus)
    with pytest.raises(SwarmnavError, match="not a swarmnav actor"):
        load_checkpoint(bogus)
    (tmp_path / "junk.pt").write_bytes(b"\x00garbage")
    with pytest.raises(SwarmnavError, match="not a readable"):
        load_checkpoint(tmp_path / "junk.pt")
    t = small_trainer(tmp_path / "r")
    path = t.save_actor(tmp_path / "a.pt")
    payload = torch.load(path, weights_only=False)
    payload["schema"] = "swarmnav.graph/0"
    torch.save(payload, tmp_path / "old.pt")
    with pytest.raises(SwarmnavError, match="schema"):
        load_checkpoint(tmp_path / "old.pt")
    t.close()


def test_fine_tuning_starts_from_another_runs_networks(tmp_path):
    source = small_trainer(tmp_path / "source")
    source.train(max_env_steps=PER_UPDATE, progress_bar=False)
    source.close()
    ckpt = tmp_path / "source" / "checkpoint.pt"
    # The trainer API: networks and value normaliser from the checkpoint, a set init_log_std replacing its std.
    tuned = small_trainer(tmp_path / "tuned", init_log_std=-1.5)
    tuned.load_networks(ckpt)
    for name in ("critic", "value_norm"):
        assert_same(params(getattr(tuned, name)), params(getattr(source, name)))
    theirs, ours = params(source.actor), params(tuned.actor)
    assert_same({k: v for k, v in ours.items() if k != "log_std"}, {k: v for k, v in theirs.items() if k != "log_std"})
    assert torch.equal(ours["log_std"], torch.full((3,), -1.5))
    assert not tuned.actor_opt.state and tuned.progress.env_steps == 0  # optimisers and progress are its own
    tuned.close()
    with pytest.raises(SwarmnavError, match="its hidden_dim is 64, this run's is 32"):
        small_trainer(tmp_path / "narrow", hidden_dim=32).load_networks(ckpt)
    # The command line: the run records where it started, its actor counts both runs' steps, and it resumes.
    from swarmnav.cli import main

    small = [f"--{k.replace('_', '-')}={v}" for k, v in SMALL.items()]
    out = tmp_path / "cli"
    argv = ["train", "--curriculum", "none", "--scenario", "easy", "--steps", str(PER_UPDATE), *small,
            "--entropy-coef", "0", "--init-from", str(ckpt), "--out", str(out), "--quiet"]  # fmt: skip
    assert main(argv) == 0
    _, meta = load_actor(out / "actor.pt")
    assert meta["trained_env_steps"] == 2 * PER_UPDATE
    run = load_checkpoint(out / "checkpoint.pt")["config"]
    assert run["init_from"] == str(ckpt) and run["init_env_steps"] == PER_UPDATE and run["ppo"]["entropy_coef"] == 0.0


def test_a_run_written_while_the_stall_memory_existed_resumes_and_one_that_used_it_is_refused(tmp_path):
    """Checkpoints of the builds that had the stall memory store ``stall_horizon_s`` in their config and its clocks in
    their world state: with the option 0 (off) the run resumes exactly as if they were not there, and saves them no
    more; with a horizon (a run that observed it) every way in refuses it, naming the file."""
    run = small_trainer(tmp_path / "run")
    run.train(max_env_steps=PER_UPDATE, progress_bar=False)
    run.close()
    path = tmp_path / "run" / "checkpoint.pt"
    ckpt = torch.load(path, weights_only=False)
    ckpt["config"]["world"]["stall_horizon_s"] = 0.0
    ckpt["world"]["_closest"], ckpt["world"]["_stall_s"] = ckpt["world"]["_distance"].copy(), ckpt["world"]["_distance"] * 0
    old = tmp_path / "old"
    old.mkdir()
    torch.save(ckpt, old / "checkpoint.pt")
    trained = []
    for folder in (tmp_path / "run", old):  # one after the other: resuming sets the process's torch RNG
        trainer = MAPPOTrainer.resume(folder)
        try:
            trainer.train(max_env_steps=2 * PER_UPDATE, progress_bar=False)
            trained.append(params(trainer.actor))
        finally:
            trainer.close()
    assert_same(trained[0], trained[1])
    saved = load_checkpoint(old / "checkpoint.pt")
    assert "stall_horizon_s" not in saved["config"]["world"] and "_stall_s" not in saved["world"]
    ckpt["config"]["world"]["stall_horizon_s"] = 2.0
    torch.save(ckpt, old / "checkpoint.pt")
    for attempt in (lambda: MAPPOTrainer.resume(old), lambda: load_actor(old / "checkpoint.pt"),
                    lambda: small_trainer(tmp_path / "ft").load_networks(old / "checkpoint.pt")):  # fmt: skip
        with pytest.raises(SwarmnavError, match="^" + re.escape(f"{old / 'checkpoint.pt'}: trained with the stall memory")):
            attempt()


def test_compiled_updates_compute_the_losses_and_gradients_of_eager_ones(tmp_path):
    """`--compile` (torch.compile of the minibatch, fused Adam) must train the same function as eager PyTorch:
    the same losses and gradients on a real rollout's minibatch, and a whole update that runs with them."""
    eager, compiled = small_trainer(tmp_path / "eager"), small_trainer(tmp_path / "compiled", compile=True)
    assert_same(params(eager.actor), params(compiled.actor))  # same seed, same initial networks
    for trainer in (eager, compiled):
        trainer._open_stage(0)
    buf = eager._rollout()
    n_agents = eager.world.config.n_uavs
    names = ("self_features", "node_features", "edge_features", "mask", "u", "log_prob", "advantages", "alive",
             "values", "returns")  # fmt: skip
    rows = SMALL["minibatch_size"] // n_agents * n_agents  # the update's minibatch shape: compiled once for both uses
    minibatch = [torch.from_numpy(buf[n]).reshape((-1,) + buf[n].shape[2:])[:rows] for n in names]

    def losses_and_gradients(trainer, losses):
        out = losses(*minibatch, n_agents=n_agents)
        trainer.actor.zero_grad()
        trainer.critic.zero_grad()
        (out[0] - 0.01 * out[1] + out[2]).backward()
        parameters = (*trainer.actor.parameters(), *trainer.critic.parameters())
        grads = [torch.zeros_like(p) if p.grad is None else p.grad.clone() for p in parameters]  # key.bias: no gradient
        return [x.detach() for x in out], grads

    reference = losses_and_gradients(eager, eager.minibatch_losses)
    fast = losses_and_gradients(compiled, compiled._losses)
    assert compiled._losses is not compiled.minibatch_losses
    for ours, theirs in zip(reference[0] + reference[1], fast[0] + fast[1], strict=True):
        torch.testing.assert_close(theirs, ours, rtol=1e-4, atol=1e-6)
    assert all(group["fused"] for opt in (compiled.actor_opt, compiled.critic_opt) for group in opt.param_groups)
    # The rollout's forward pass (the actor's mean and std, the critic's value) is compiled too.
    obs = eager._tensors(eager.graph)
    with torch.no_grad():
        reference, fast = (t._policy_and_value(*obs, n_agents=n_agents) for t in (eager, compiled))
    assert compiled._policy_and_value is not eager._policy_and_value
    for ours, theirs in zip(reference, fast, strict=True):
        torch.testing.assert_close(theirs, ours, rtol=1e-4, atol=1e-6)
    stats = compiled._update(compiled._rollout(), 1.0)
    assert all(np.isfinite(v) for v in stats.values()), stats
    for trainer in (eager, compiled):
        trainer.close()


def test_an_update_shared_between_processes_is_the_update_of_one_process(tmp_path):
    """`--update-procs 2`: the critic's half of every update runs in a worker process while the actor's runs in
    the trainer's. The same rollout must give the same networks, optimiser states and statistics as one process;
    the next update goes on from the worker's critic; a worker that dies is one clear line."""
    one, two = small_trainer(tmp_path / "one"), small_trainer(tmp_path / "two", update_procs=2)
    try:
        bufs = []
        for trainer in (one, two):
            trainer._open_stage(0)
            bufs.append(trainer._rollout())
        assert np.array_equal(bufs[0]["u"], bufs[1]["u"])  # same seed: the same experience
        for _ in range(2):
            stats = [trainer._update(buf, 1.0) for trainer, buf in zip((one, two), bufs, strict=True)]
            assert two._critic_proc is not None and two._critic_proc.proc.is_alive()
            for name in stats[0]:
                assert stats[1][name] == pytest.approx(stats[0][name], rel=1e-6, abs=1e-9), name
            for net in ("actor", "critic"):
                ours, theirs = params(getattr(one, net)), params(getattr(two, net))
                for key in ours:
                    torch.testing.assert_close(theirs[key], ours[key], rtol=1e-6, atol=1e-8)
            for opt in ("actor_opt", "critic_opt"):
                ours, theirs = getattr(one, opt).state_dict()["state"], getattr(two, opt).state_dict()["state"]
                assert ours.keys() == theirs.keys()
                for index in ours:
                    for moment in ("exp_avg", "exp_avg_sq"):
                        torch.testing.assert_close(theirs[index][moment], ours[index][moment], rtol=1e-5, atol=1e-12)
        two._critic_proc.proc.kill()
        two._critic_proc.proc.join()
        with pytest.raises(SwarmnavError, match="critic update process exited"):
            two._update(bufs[1], 1.0)
    finally:
        for trainer in (one, two):
            trainer.close()


def test_death_masking_a_crashed_agents_steps_move_neither_loss(tmp_path):
    """A crashed agent's steps (its action, log-prob, advantage, old value and return) are excluded from the actor
    and value losses: perturbing them leaves both losses and all gradients unchanged, while perturbing a flying
    agent's step changes them. The rollout of the crash world marks crashed agents and ends their GAE at the crash."""
    hard = Curriculum("test", (Stage("hard", 10 * PER_UPDATE),))
    trainer = small_trainer(tmp_path, hard, buffer_size=4 * 40 * 5, minibatch_size=4 * 40 * 5)
    trainer._open_stage(0)
    buf = trainer._rollout()
    alive, dones = buf["alive"], buf["dones"]
    assert (alive == 0).any(), "the rollout should see some crashes"
    crashed_at = (alive[:-1] > 0) & (alive[1:] == 0)
    assert (dones[:-1][crashed_at] == 1).all()  # no bootstrap past a crash
    n_agents = trainer.world.config.n_uavs
    names = ("self_features", "node_features", "edge_features", "mask", "u", "log_prob", "advantages", "alive",
             "values", "returns")  # fmt: skip
    batch = {n: torch.from_numpy(buf[n][: alive.shape[0]]).reshape((-1,) + buf[n].shape[2:]).clone() for n in names}

    def losses_and_gradients(data):
        out = trainer.minibatch_losses(*(data[n] for n in names), n_agents=n_agents)
        trainer.actor.zero_grad()
        trainer.critic.zero_grad()
        (out[0] + out[2]).backward()
        parameters = (*trainer.actor.parameters(), *trainer.critic.parameters())
        return [out[0].detach(), out[2].detach()] + [torch.zeros_like(p) if p.grad is None else p.grad.clone()
                                                     for p in parameters]  # fmt: skip

    def perturbed(rows):
        data = {n: t.clone() for n, t in batch.items()}
        gen = torch.Generator().manual_seed(1)
        for name in ("u", "log_prob", "advantages", "values", "returns"):
            data[name][rows] += 3.0 * torch.randn(data[name][rows].shape, generator=gen)
        return data

    reference = losses_and_gradients(batch)
    dead = batch["alive"] == 0
    for ours, theirs in zip(reference, losses_and_gradients(perturbed(dead)), strict=True):
        torch.testing.assert_close(theirs, ours, rtol=0, atol=0)
    flying = torch.zeros_like(dead)
    flying[int(torch.nonzero(~dead)[0])] = True
    changed = losses_and_gradients(perturbed(flying))
    assert not torch.equal(changed[0], reference[0]) and not torch.equal(changed[1], reference[1])
    trainer.close()


def test_the_worlds_placement_is_trained_on_recorded_and_resumed(tmp_path):
    curriculum = Curriculum("test", (Stage("hard", 2 * PER_UPDATE),))
    t = MAPPOTrainer(build(MAPPOConfig, **SMALL), curriculum, 0, tmp_path, placement="uniform")
    t.train(max_env_steps=PER_UPDATE, progress_bar=False)
    assert t.world.config.obstacle_placement == "uniform"
    t.close()
    resumed = MAPPOTrainer.resume(tmp_path)
    assert resumed.placement == "uniform" and resumed.world.config.obstacle_placement == "uniform"
    resumed.train(progress_bar=False)
    _, meta = load_actor(tmp_path / "actor.pt")
    assert meta["world"]["obstacle_placement"] == "uniform"
    _, snapshot = load_actor(actor_file_from_checkpoint(tmp_path / "checkpoint.pt", tmp_path / "s.pt"))
    assert snapshot["world"]["obstacle_placement"] == "uniform"
    resumed.close()


class RandomPolicy:
    name = "random"

    def __init__(self, seed=0):
        self.rng = np.random.default_rng(seed)

    def act(self, graph):
        return self.rng.uniform(-1, 1, graph.self_features.shape[:-1] + (3,))


def test_short_training_clearly_beats_a_random_policy(tmp_path):
    """A real learning check: 96k env steps on a light scenario (about a minute on 2 cores)."""
    curriculum = Curriculum("learn", (Stage("easy", 96_000),))
    cfg = build(MAPPOConfig, n_worlds=32, buffer_size=32 * 50 * 5)
    trainer = MAPPOTrainer(cfg, curriculum, 0, tmp_path, n_uavs=3)
    actor_path = trainer.train(progress_bar=False)
    trainer.close()
    config = scenario_config("easy", uavs=3)
    trained = evaluate(TorchPolicy(actor_path), config, 40, seed=1_000_000).summary
    random = evaluate(RandomPolicy(), config, 40, seed=1_000_000).summary
    # in the crash world a random UAV crashes in every episode (one -100 and out): the trained ones mostly do not
    assert trained["collision_rate"] < random["collision_rate"] - 30, (trained, random)
    assert trained["average_return"] > random["average_return"] + 75, (trained, random)
    assert trained["success_rate"] > random["success_rate"] + 5, (trained, random)


def _episode(seed, arrived, collisions):
    n = len(arrived)
    return EpisodeResult(seed, np.zeros(n), np.array(arrived), np.array(collisions), steps=10)


def test_training_seeds_replay_failed_scenarios_and_draw_plainly_without_replay():
    plain = TrainingSeeds(np.random.default_rng(7))
    plain.record([_episode(5, [False], [0])])
    assert plain.pool == []  # nothing kept without replay
    reference = np.random.default_rng(7)
    assert [plain() for _ in range(5)] == [int(reference.integers(0, EVALUATION_SEED_START)) for _ in range(5)]

    seeds = TrainingSeeds(np.random.default_rng(0), replay=0.9, capacity=3)
    seeds.record([_episode(11, [True, True], [0, 0]),  # a success: not kept
                  _episode(12, [True, False], [0, 0]),  # a timeout
                  _episode(13, [True, True], [1, 0])])  # fmt: skip  # a collision
    assert seeds.pool == [12, 13]
    drawn = [seeds() for _ in range(40)]
    assert drawn.count(12) == drawn.count(13) == 1 and seeds.pool == []  # replayed once each: they left the pool
    seeds.record([_episode(s, [False], [0]) for s in (1, 2, 3, 4)])
    assert seeds.pool == [2, 3, 4]  # the newest failures
    with pytest.raises(SwarmnavError, match="replay_failed must be in"):
        build(MAPPOConfig, replay_failed=1.0)


# -- checkpoints written before the config's parts -----------------------------------------------
ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]


def committed(pattern: str) -> list:
    import subprocess

    names = subprocess.run(["git", "ls-files", pattern], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    return [ROOT / name for name in names.split() if (ROOT / name).is_file()]


def test_every_committed_training_checkpoint_reads_its_config_into_the_parts():
    """Checkpoints written before the config's parts store it flat; later ones store it nested. Both read; a
    baseline's run reads into its own config class."""
    from swarmnav.train.baseline_config import RMADDPGConfig, RMAPPOConfig

    paths = committed("policies/**checkpoint.pt")
    assert len(paths) >= 10
    for path in paths:
        checkpoint = torch.load(path, map_location="cpu", weights_only=False, mmap=True)
        stored = checkpoint["config"]
        if checkpoint.get("algo") in ("rmappo", "rmaddpg", "rmatd3"):  # a baseline's run: its own config, always nested
            cls = RMAPPOConfig if checkpoint["algo"] == "rmappo" else RMADDPGConfig
            read = cls.from_dict(stored).to_dict()
            if "flat_layout" not in stored:  # a run from before the typed layout trained on the nearest-first one
                assert read.pop("flat_layout") == "nearest", path
            if checkpoint["algo"] == "rmappo" and "critic_input" not in stored:  # before the option: centralised
                assert read.pop("critic_input") == "central", path
            if checkpoint["algo"] == "rmappo" and "action_squash" not in stored:  # before the option: tanh
                assert read.pop("action_squash") == "tanh", path
            if checkpoint["algo"] == "rmappo" and "recurrence" not in stored:  # before the option: the GRU
                assert read.pop("recurrence") == "gru", path
            assert read == stored, path
            continue
        if stored.get("progress_reward", "euclidean") != "euclidean":  # a reward swarmnav no longer has: refused
            with pytest.raises(SwarmnavError, match="geodesic progress reward"):
                MAPPOConfig.from_dict(stored)
            continue
        if stored.get("stall_horizon_s"):  # the stall memory, which swarmnav no longer has: refused
            with pytest.raises(SwarmnavError, match="trained with the stall memory"):
                MAPPOConfig.from_dict(stored)
            continue
        config = MAPPOConfig.from_dict(stored)
        if "ppo" in stored or "world" in stored:  # written nested, by a build with the parts: it reads back as written
            assert config.to_dict() == stored, path
            continue
        for name, value in stored.items():  # every stored field lands on the option of its name
            if name not in ("anneal_lr", "value_norm", "progress_reward", "stall_horizon_s"):  # mapped or dropped
                assert flat_options(config)[name] == value, (path, name)
        assert MAPPOConfig.from_dict(config.to_dict()) == config  # and this build's nested dict reads back the same


def test_every_committed_actor_file_still_loads():
    from swarmnav.cli import load_policy

    paths = committed("policies/**actor.pt")
    assert len(paths) >= 10
    world = scenario_config("easy")
    for path in paths:
        assert load_policy(str(path), world) is not None, path


def test_a_committed_checkpoint_written_flat_resumes_and_saves_its_config_nested(tmp_path):
    """policies/training/ft9b-replay-event: a fine-tune with replayed failures, written before crash semantics (so
    its world is fly-on) and before the config's parts; it resumes exactly where it stopped, for one update."""
    import shutil

    source = ROOT / "policies/training/ft9b-replay-event/checkpoint.pt"
    shutil.copy2(source, tmp_path / "checkpoint.pt")
    trainer = MAPPOTrainer.resume(tmp_path, torch_threads=1)
    try:
        config, start = trainer.config, trainer.progress.env_steps
        assert (config.ppo.actor_lr, config.ppo.critic_lr, config.world.replay_failed) == (5e-5, 2e-4, 0.5)
        assert config.world.collision_model == "fly-on" and trainer.world.config.collision_model == "fly-on"
        assert start == 640_000 and trainer.world.n_worlds == 64
        trainer.train(max_env_steps=start + 1, progress_bar=False)  # one update: 100 steps of its 64 worlds
        assert trainer.progress.env_steps == start + 6400
    finally:
        trainer.close()
    saved = load_checkpoint(tmp_path / "checkpoint.pt")["config"]
    assert saved["world"]["collision_model"] == "fly-on" and saved["ppo"]["actor_lr"] == 5e-5
    assert MAPPOConfig.from_dict(saved) == config
