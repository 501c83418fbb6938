"""The paper's baselines (RMAPPO, RMADDPG, RMATD3): their own math, sequences and memory, files, learning."""

import copy
import csv
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from swarmnav.cli import build_parser, main, train_config
from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.graph import build_neighbour_graph
from swarmnav.sim_hil.evaluate import evaluate
from swarmnav.sim_hil.scenario import scenario_config
from swarmnav.train import runner as runner_module
from swarmnav.train.baseline_config import RMADDPGConfig, RMAPPOConfig, RMATD3Config
from swarmnav.train.checkpoint import load_actor
from swarmnav.train.config import FLAT_LAYOUTS, Curriculum, MAPPOConfig, Stage
from swarmnav.train.flat_actor_ab import ACTORS, DiagnosticTrainer, arm_file, fly, load_arm, typed_flat
from swarmnav.train.mappo import MAPPOTrainer
from swarmnav.train.networks import squashed_gaussian_log_prob
from swarmnav.train.offpolicy import (
    OffPolicyTrainer,
    SequenceReplay,
    agent_q_values,
    normalised_joint,
    smoothed_target_actions,
    soft_update,
    td_targets,
)
from swarmnav.train.options import build
from swarmnav.train.recurrent import (
    ACTION_DIM,
    QCritic,
    RecurrentCore,
    RecurrentGaussianActor,
    centralised,
    flat_observation,
    flat_observation_dim,
)
from swarmnav.train.recurrent_policy import RecurrentPolicy, load_recurrent_actor
from swarmnav.train.rmappo import RMAPPOTrainer
from swarmnav.train.runner import PROGRESS_COLUMNS, save_actor_file

torch.set_num_threads(1)


def params(module):
    return {k: v.clone() for k, v in module.state_dict().items()}


def assert_same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)


@pytest.fixture
def short_episodes(monkeypatch):
    """Make the trainers' worlds end episodes every few steps (resumed trainers too), so resets fall inside
    chunks and windows."""

    def apply(max_steps=7, obstacles=None):
        def config(scenario, uavs=None, n_obstacles=None, placement=None):
            c = dataclasses.replace(scenario_config(scenario, uavs, n_obstacles, placement), max_steps=max_steps)
            return c if obstacles is None else dataclasses.replace(c, n_obstacles=obstacles)

        monkeypatch.setattr(runner_module, "scenario_config", config)  # every trainer's world_config

    return apply


# -- the observation and the recurrent core -------------------------------------------------------
def test_flat_observation_layout_and_size():
    k = 12
    positions = np.array([[1.0, 1.0, 1.0], [1.5, 1.0, 1.0]])
    graph = build_neighbour_graph(positions, np.zeros((2, 3)), positions + [2.0, 0.0, 0.0], np.array([[1.0, 2.0, 1.0]]),
                                  (6.0, 6.0, 2.0), k=k)  # fmt: skip
    for layout in FLAT_LAYOUTS:
        flat = flat_observation(graph, layout)
        assert flat.shape == (2, 6 + k * 22) == (2, flat_observation_dim(k)) and flat.dtype == np.float32
        np.testing.assert_array_equal(flat[:, :6], graph.self_features)
    assert flat_observation_dim(24) == 534
    flat = flat_observation(graph, "nearest")  # the graph's slots in its order
    for i in range(2):
        for j in range(k):
            slot = flat[i, 6 + 22 * j : 6 + 22 * (j + 1)]
            np.testing.assert_array_equal(slot[:14], graph.node_features[i, j])
            np.testing.assert_array_equal(slot[14:21], graph.edge_features[i, j])
            assert slot[21] == graph.mask[i, j]
    slots = flat[:, 6:].reshape(2, k, 22)
    assert (~graph.mask).any() and not slots[~graph.mask].any()  # empty slots: all zeros, mask 0 included
    # typed: the same slots, each entity at its type's place; nothing dropped here (K holds them all)
    typed = flat_observation(graph, "typed")[:, 6:].reshape(2, k, 22)
    for i in range(2):
        filled = sorted(map(tuple, slots[i][graph.mask[i]]))
        assert sorted(map(tuple, typed[i][typed[i][:, 21] > 0])) == filled
    kinds = typed[..., 10:14].argmax(-1)
    assert (typed[:, 0, 12] == 1).all()  # the own target first
    assert (kinds[:, 7] == 0).all() and (typed[:, 7, 21] == 1).all()  # one other UAV (N - 1 = 1 slot), in range
    assert (kinds[:, 8:][typed[:, 8:, 21] > 0] == 1).all()  # then the obstacles
    # the walls at their own places: -x, +x, -y, +y, -z, +z, each where in range (the arena is 2 m tall: both z)
    for wall in range(6):
        seen = typed[:, 1 + wall, 21] > 0
        axis, sign = divmod(wall, 2)
        assert (typed[seen, 1 + wall, 13] == 1).all()
        assert (np.sign(typed[seen, 1 + wall, axis]) == (1 if sign else -1)).all()
    assert (typed[:, 5:7, 21] == 1).all()
    # the centralised input: every agent's vector, own first, then the others in cyclic order
    x = torch.arange(3 * 2, dtype=torch.float32).reshape(3, 2)
    torch.testing.assert_close(centralised(x), torch.tensor([[0, 1, 2, 3, 4, 5], [2, 3, 4, 5, 0, 1], [4, 5, 0, 1, 2, 3.0]]))


def test_in_the_typed_layout_a_nearer_target_does_not_move_the_walls():
    """A UAV at mid-height of the 2 m arena with its target 1.2 m, then 0.8 m away: in the graph's nearest-first order
    the target overtakes the floor and the ceiling (1 m away) and every slot's meaning shifts; in the typed layout
    each entity keeps its place, and only the target's own numbers change."""
    far, near = (build_neighbour_graph(np.array([[3.0, 3.0, 1.0]]), np.zeros((1, 3)), np.array([[3.0 + d, 3.0, 1.0]]),
                                       np.zeros((0, 3)), (6.0, 6.0, 2.0), k=8) for d in (1.2, 0.8))  # fmt: skip
    types = {layout: [flat_observation(g, layout)[0, 6:].reshape(8, 22)[:, 10:14].argmax(-1) for g in (far, near)]
             for layout in FLAT_LAYOUTS}  # fmt: skip
    assert (types["nearest"][0] != types["nearest"][1]).any()
    np.testing.assert_array_equal(types["typed"][0], types["typed"][1])
    a, b = (flat_observation(g, "typed")[0, 6:].reshape(8, 22) for g in (far, near))
    np.testing.assert_array_equal(a[1:], b[1:])
    assert not np.array_equal(a[0], b[0])


def test_a_baseline_run_from_before_the_typed_layout_reads_as_nearest():
    old = RMAPPOConfig().to_dict()
    del old["flat_layout"]
    assert RMAPPOConfig.from_dict(old).flat_layout == "nearest"
    assert RMAPPOConfig.from_dict(RMAPPOConfig().to_dict()).flat_layout == "typed"
    old = {k: v for k, v in RMADDPGConfig().to_dict().items() if k != "flat_layout"}
    assert RMADDPGConfig.from_dict(old).flat_layout == "nearest"
    # an actor file from before it: evaluated on the layout it was trained on
    old_actor = Path(__file__).resolve().parents[1] / "policies/budget-easy-300000/rmappo-easy-300k/actor.pt"
    assert RecurrentPolicy(old_actor).meta["flat_layout"] == "nearest"
    assert RecurrentPolicy(old_actor).actor.squash == "tanh"  # and before the clip squash: tanh


def test_an_rmappo_actor_file_flies_its_own_squash(tmp_path):
    config = RMAPPOConfig(k=24, n_worlds=1, action_squash="clip")
    trainer = RMAPPOTrainer(config, Curriculum("t", (Stage("easy", 1),)), 0, tmp_path, n_uavs=2)
    path = trainer.save_actor(tmp_path / "clip.pt")
    trainer.close()
    policy = RecurrentPolicy(path)
    assert policy.meta["action_squash"] == "clip" and policy.actor.squash == "clip"


def test_gru_hidden_resets_at_an_episode_start():
    torch.manual_seed(0)
    core = RecurrentCore(5, 8)
    x, h0 = torch.randn(2, 6, 5), torch.randn(2, 8)
    first = torch.zeros(2, 6)
    first[0, 3] = 1.0  # series 0: a new episode starts at step 3
    out, _ = core.sequence(x, h0, first)
    fresh, _ = core.sequence(x[:, 3:], torch.zeros(2, 8), torch.zeros(2, 3))
    torch.testing.assert_close(out[0, 3:], fresh[0])  # from the reset on, nothing of the old episode remains
    assert not torch.allclose(out[1, 3:], fresh[1], atol=1e-3)  # series 1 carries its memory on
    # step by step is the same computation
    h, steps = h0, []
    for t in range(6):
        y, h = core.step(x[:, t], h, first[:, t])
        steps.append(y)
    torch.testing.assert_close(torch.stack(steps, 1), out, rtol=1e-5, atol=1e-6)


# -- RMAPPO ---------------------------------------------------------------------------------------
def small_rmappo(out, steps=3 * 4 * 30, seed=0, **options):
    config = build(RMAPPOConfig, n_worlds=4, buffer_size=4 * 30 * 2, minibatch_size=40, ppo_epochs=2, k=8, **options)
    return RMAPPOTrainer(config, Curriculum("t", (Stage("easy", steps),)), seed, out, n_uavs=2)


@pytest.mark.parametrize("critic_input, action_squash", [("central", "tanh"), ("local", "clip")])
def test_rmappo_chunks_replay_the_rollout_exactly(tmp_path, short_episodes, critic_input, action_squash):
    """Chunked BPTT from the stored hidden states reproduces the rollout's log-probabilities and values,
    episode starts inside chunks included; without the resets it would not. The critic sees every agent's
    observation (central) or its own (local); the action is tanh(u) or clip(u, -1, 1)."""
    short_episodes(max_steps=7)
    t = small_rmappo(tmp_path, critic_input=critic_input, action_squash=action_squash)
    assert t.critic.core.input_norm.normalized_shape == (t.obs_dim * (2 if critic_input == "central" else 1),)
    t._open_stage(0)
    t._rollout()  # the second rollout starts with hidden states carried over
    buf = t._rollout()
    assert buf["first"].shape == (30, 4) and buf["first"][1:].sum() >= 4 * 3
    before = copy.deepcopy(t.value_norm)
    data = t._chunk_tensors(buf)
    chunks = torch.arange(3 * 4 * 2)
    with torch.no_grad():
        out = t._chunk_forward(data, chunks)
        torch.testing.assert_close(t.actor.log_prob(out["u"], out["mu"], t.actor.std()), out["log_prob"],
                                   rtol=0, atol=1e-4)  # fmt: skip
        rollout_values = t.value_norm.denormalize(out["norm_old_values"])
        torch.testing.assert_close(before.denormalize(out["values"]), rollout_values, rtol=1e-4, atol=1e-3)
        data["first"] = torch.zeros_like(data["first"])  # forget the episode starts: the replay goes wrong
        wrong = t._chunk_forward(data, chunks)
        assert (t.actor.log_prob(wrong["u"], wrong["mu"], t.actor.std()) - out["log_prob"]).abs().max() > 1e-3
    t.close()


def test_rmappo_action_squashes():
    """tanh: a = tanh(u), log pi with the tanh's Jacobian; clip (the MAPPO reference's): a = clip(u, -1, 1), log pi
    the Gaussian density of u itself. Evaluation flies the squashed mean either way."""
    torch.manual_seed(0)
    u, mu, std = torch.randn(64, 3) * 2, torch.randn(64, 3), torch.rand(3) + 0.3
    tanh, clip = RecurrentGaussianActor(10, 8, "tanh"), RecurrentGaussianActor(10, 8, "clip")
    torch.testing.assert_close(tanh.action(u), torch.tanh(u))
    torch.testing.assert_close(clip.action(u), u.clamp(-1, 1))
    assert clip.action(u).abs().max() == 1.0 and (clip.action(u).abs() == 1.0).any()
    gaussian = torch.distributions.Normal(mu, std).log_prob(u).sum(-1)
    torch.testing.assert_close(clip.log_prob(u, mu, std), gaussian)
    torch.testing.assert_close(tanh.log_prob(u, mu, std), squashed_gaussian_log_prob(u, mu, std))
    x, h, first = torch.randn(5, 10), torch.zeros(5, 8), torch.ones(5)
    clip.load_state_dict(tanh.state_dict())
    with torch.no_grad():
        tanh.head.bias.fill_(3.0)
        clip.head.bias.fill_(3.0)
        a_tanh, _ = tanh.deterministic_step(x, h, first)
        a_clip, _ = clip.deterministic_step(x, h, first)
    mean, _ = tanh.step(x, h, first)
    torch.testing.assert_close(a_tanh, torch.tanh(mean.detach()))
    torch.testing.assert_close(a_clip, mean.detach().clamp(-1, 1))
    with pytest.raises(ValueError, match="unknown action squash"):
        RecurrentGaussianActor(10, 8, "softsign")


def test_rmappo_without_recurrence_is_the_mlp_alone_and_flies_from_its_actor_file(tmp_path, short_episodes):
    """recurrence none (MAPPO's feed-forward base): no GRU weights, an output that neither the hidden state nor an
    episode start changes, a sequence that is its steps; the actor file says so and evaluation builds the same net."""
    short_episodes(max_steps=7)
    t = small_rmappo(tmp_path, recurrence="none")
    assert not any("gru" in name or "output_norm" in name for name in t.actor.state_dict())
    assert not any("gru" in name for name in t.critic.state_dict())
    x, first = torch.randn(6, t.obs_dim), torch.zeros(6)
    with torch.no_grad():
        mu, h = t.actor.step(x, torch.zeros(6, 64), first)
        mu_other, _ = t.actor.step(x, torch.randn(6, 64), torch.ones(6))
        seq, _ = t.actor.sequence(x.reshape(2, 3, -1), torch.zeros(2, 64), torch.zeros(2, 3))
    torch.testing.assert_close(mu, mu_other)
    torch.testing.assert_close(seq.reshape(6, 3), mu)
    t.train(max_env_steps=2 * 4 * 30, progress_bar=False)
    path = t.out_dir / "ff_actor.pt"
    save_actor_file(t.actor, t.config, t.world_config(0), t.obs_dim, path)
    actor, meta = load_recurrent_actor(path)
    assert meta["recurrence"] == "none" and actor.core.recurrence == "none"
    assert_same(params(actor), params(t.actor))
    t.close()
    with pytest.raises(ValueError, match="unknown recurrence"):
        RecurrentGaussianActor(10, 8, "tanh", "lstm")


@pytest.mark.parametrize("actor", ACTORS)
def test_the_flat_actor_ab_trains_rmappos_actor_on_its_observation_in_the_graph_trainer(tmp_path, short_episodes, actor):
    """train/flat_actor_ab.py: the graph trainer's inputs, flattened, are exactly RMAPPO's typed observation; each arm's
    actor trains; its files are refused by the tools that load actors."""
    short_episodes(max_steps=7)
    config = build(MAPPOConfig, n_worlds=4, buffer_size=4 * 30 * 2, minibatch_size=40, ppo_epochs=2, k=8)
    t = DiagnosticTrainer(config, Curriculum("t", (Stage("easy", 2 * 4 * 30),)), 0, tmp_path, n_uavs=2, actor=actor,
                          hidden_dim=16)  # fmt: skip
    t._open_stage(0)
    inputs = t._tensors(t.graph)
    np.testing.assert_array_equal(typed_flat(*inputs, n_agents=2).numpy(), flat_observation(t.graph, "typed").reshape(8, -1))
    before = params(t.actor)
    t.train(progress_bar=False)
    assert any(not torch.equal(before[name], value) for name, value in t.actor.state_dict().items())
    t.close()
    loaded, steps = load_arm(arm_file(tmp_path, actor), actor, 8, 2)
    assert steps == t.progress.env_steps
    assert_same(params(loaded), params(t.actor))
    flown = fly(loaded, "easy", 3, k=8, n_uavs=2)  # every UAV's flight, its nearest approach recorded once
    assert flown["flights"] == 6
    assert abs(sum(flown["rates_percent"].values()) - 100.0) < 1e-6
    if actor == "graph":  # the control is EC-InforMAPPO's own actor, in its own file
        return
    assert not (tmp_path / "actor.pt").exists()  # every actor.pt is one `swarmnav eval` flies
    for name in ("arm.pt", "checkpoint.pt"):
        with pytest.raises(SwarmnavError, match="not a swarmnav"):
            load_actor(tmp_path / name)


def test_rmappo_resume_continues_exactly(tmp_path, short_episodes):
    short_episodes(max_steps=7)
    per_update = 4 * 30
    straight = small_rmappo(tmp_path / "straight")
    straight.train(max_env_steps=3 * per_update, progress_bar=False)
    interrupted = small_rmappo(tmp_path / "resumed")
    interrupted.train(max_env_steps=per_update, progress_bar=False)
    interrupted.close()
    resumed = RMAPPOTrainer.resume(tmp_path / "resumed")
    assert resumed.progress.env_steps == per_update
    resumed.train(max_env_steps=3 * per_update, progress_bar=False)
    assert_same(params(resumed.actor), params(straight.actor))
    assert_same(params(resumed.critic), params(straight.critic))
    straight.close()
    resumed.close()


# -- RMADDPG / RMATD3: the update's pieces ------------------------------------------------------
def test_td_targets_match_a_hand_computation():
    gamma = 0.9
    rewards = torch.tensor([1.0, 2.0, -3.0])
    dones = torch.tensor([0.0, 1.0, 0.0])  # the episode ended at the second transition: no bootstrap there
    q1, q2 = torch.tensor([10.0, 20.0, 4.0]), torch.tensor([5.0, 30.0, 6.0])
    torch.testing.assert_close(td_targets(rewards, dones, q1, None, gamma), torch.tensor([1 + 9.0, 2.0, -3 + 3.6]))
    # twin critics: the smaller target value of the two
    torch.testing.assert_close(td_targets(rewards, dones, q1, q2, gamma), torch.tensor([1 + 4.5, 2.0, -3 + 3.6]))


def test_target_policy_smoothing_noise_is_clipped():
    g = torch.Generator().manual_seed(0)
    zeros = torch.zeros(20_000, 3)
    wide = smoothed_target_actions(zeros, noise_std=10.0, noise_clip=0.5, generator=g)
    assert wide.max() == 0.5 and wide.min() == -0.5  # the clip bounds are reached and never passed
    narrow = smoothed_target_actions(zeros, noise_std=0.2, noise_clip=0.5, generator=g)
    assert 0.18 < float(narrow.std()) < 0.2 and narrow.abs().max() <= 0.5
    edge = smoothed_target_actions(torch.full((1000, 3), 0.9), noise_std=10.0, noise_clip=0.5, generator=g)
    assert edge.max() == 1.0 and edge.min() == pytest.approx(0.4)  # kept in the action space


def small_off_policy(out, algo="rmatd3", steps=2 * 2 * 30, seed=0, n_uavs=2, **kw):
    cls = RMATD3Config if algo == "rmatd3" else RMADDPGConfig
    config = cls(**{"n_worlds": 2, "k": 8, "replay_size": 2 * 200, "random_warmup_env_steps": 40, "steps_per_iteration": 30,
                    "env_steps_per_gradient_step": 4, "minibatch_size": 80, "burn_in": 3, "chunk_length": 4, **kw})  # fmt: skip
    return OffPolicyTrainer(config, Curriculum("t", (Stage("easy", steps),)), seed, out, n_uavs=n_uavs)


@pytest.mark.parametrize("algo, delay", [("rmatd3", 2), ("rmaddpg", 1)])
def test_actor_and_targets_update_every_policy_delay_critic_updates(tmp_path, algo, delay):
    t = small_off_policy(tmp_path, algo, replay_size=2 * 20)
    t._open_stage(0)
    for _ in range(12):
        t._collect_step(explore_randomly=True)
    actor, target = params(t.actor), params(t.critics_target)
    for n in range(1, 6):
        t.gradient_step()
        changed = any(not torch.equal(actor[k], v) for k, v in t.actor.state_dict().items())
        assert changed == (n >= delay)
        assert t.counters["critic_updates"] == n and t.counters["actor_updates"] == n // delay
        targets_moved = any(not torch.equal(target[k], v) for k, v in t.critics_target.state_dict().items())
        assert targets_moved == (n >= delay)
    assert len(t.critics) == (2 if algo == "rmatd3" else 1)
    t.close()


def test_per_agent_q_values_equal_the_critic_on_its_centralised_inputs():
    """The gradient step's critics (agent_q_values) give what QCritic.forward gives on the materialised own-first
    inputs, for every agent, twin critics at once, and with each agent's own action replaced (the actor loss)."""
    torch.manual_seed(0)
    N, D = 3, 11
    critics = torch.nn.ModuleList(QCritic(D, N, 16) for _ in range(2))
    for critic in critics:  # a non-trivial affine LayerNorm, so that folding it into the first layer is tested
        torch.nn.init.normal_(critic.obs_norm.weight, 1.0, 0.3)
        torch.nn.init.normal_(critic.obs_norm.bias, 0.0, 0.3)
    obs, actions, own = torch.randn(4, 7, N, D) * 3 + 1, torch.rand(4, 7, N, ACTION_DIM) * 2 - 1, torch.rand(4, 7, N, 3)
    joint = normalised_joint(obs, critics[0].obs_norm.eps)
    for critic, q in zip(critics, agent_q_values(critics, joint, actions), strict=True):
        torch.testing.assert_close(q, critic(centralised(obs), centralised(actions)), rtol=1e-5, atol=1e-5)
    with_own = centralised(actions).reshape(4, 7, N, N, ACTION_DIM).clone()
    with_own[:, :, :, 0] = own  # agent i's input: its own action first
    q = agent_q_values(critics[:1], joint, actions, own_actions=own)[0]
    torch.testing.assert_close(q, critics[0](centralised(obs), with_own.flatten(-2)), rtol=1e-5, atol=1e-5)


def reference_gradient_step(self):
    """OffPolicyTrainer.gradient_step as it was before the speed work (QCritic.forward on the materialised own-first
    inputs), kept here only to prove that the faster step computes the same update."""
    cfg = self.config
    batch = self._batch()
    S, window, N, D = batch["obs"].shape
    burn, L = cfg.burn_in, cfg.chunk_length
    series_obs = batch["obs"].transpose(1, 2).reshape(S * N, window, D)
    series_first = batch["first"][:, None, :].expand(S, N, window).reshape(S * N, window)
    h0 = batch["hidden"].reshape(S * N, -1)

    def per_step(x):
        return x.reshape(S, N, x.shape[1], ACTION_DIM).transpose(1, 2)

    mask = batch["mask"]
    count = mask.sum().clamp(min=1.0)
    central_obs = centralised(batch["obs"][:, burn : burn + L])
    with torch.no_grad():
        next_actions, _ = self.actor_target.sequence(series_obs, h0, series_first)
        next_actions = per_step(next_actions)[:, burn + 1 :]
        if self.td3:
            next_actions = smoothed_target_actions(next_actions, cfg.policy_noise, cfg.noise_clip, self.action_rng)
        next_obs, next_joint = centralised(batch["obs"][:, burn + 1 :]), centralised(next_actions)
        next_q = [critic(next_obs, next_joint) for critic in self.critics_target]
        target = td_targets(batch["reward"], batch["done"], next_q[0], next_q[1] if self.td3 else None, cfg.gamma)
    joint = centralised(batch["action"])
    q = [critic(central_obs, joint) for critic in self.critics]
    critic_loss = sum((((qi - target) ** 2) * mask).sum() / count for qi in q)
    self.critic_opt.zero_grad(set_to_none=True)
    critic_loss.backward()
    torch.nn.utils.clip_grad_norm_(self.critics.parameters(), cfg.max_grad_norm)
    self.critic_opt.step()
    self.counters["critic_updates"] += 1
    stats = {"value_loss": float(critic_loss.detach()) / len(q), "q_mean": float((q[0].detach() * mask).sum() / count)}
    if self.counters["critic_updates"] % self.policy_delay == 0:
        h = h0
        if burn > 0:
            with torch.no_grad():
                _, h = self.actor.sequence(series_obs[:, :burn], h0, series_first[:, :burn])
        mu, _ = self.actor.sequence(series_obs[:, burn : burn + L], h, series_first[:, burn : burn + L])
        own_first = joint.reshape(S, L, N, N, ACTION_DIM)
        joint_with_policy = torch.cat([per_step(mu)[:, :, :, None, :], own_first[:, :, :, 1:, :]], dim=3).flatten(-2)
        self.critics[0].requires_grad_(False)
        actor_loss = -(self.critics[0](central_obs, joint_with_policy) * mask).sum() / count
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.critics[0].requires_grad_(True)
        torch.nn.utils.clip_grad_norm_(self.actor.parameters(), cfg.max_grad_norm)
        self.actor_opt.step()
        for target_net, source in ((self.actor_target, self.actor), (self.critics_target, self.critics)):
            with torch.no_grad():
                for t, s in zip(target_net.parameters(), source.parameters(), strict=True):
                    t.lerp_(s, cfg.tau)
        self.counters["actor_updates"] += 1
        stats["policy_loss"] = float(actor_loss.detach())
    return stats


@pytest.mark.parametrize("algo", ["rmaddpg", "rmatd3"])
def test_gradient_steps_equal_the_reference_implementation(tmp_path, short_episodes, algo):
    """Same seed, same replay: the fast gradient step gives the reference's losses and parameters, step after step,
    to float32 rounding (the sums run in another order, so bit-equality is not expected)."""
    short_episodes(max_steps=9)
    trainers = []
    for name in ("fast", "reference"):
        t = small_off_policy(tmp_path / name, algo, n_uavs=3, minibatch_size=3 * 4 * 6, k=7)
        t._open_stage(0)
        for _ in range(30):
            t._collect_step(explore_randomly=True)
        trainers.append(t)
    fast, reference = trainers
    for _ in range(6):
        got, want = fast.gradient_step(), reference_gradient_step(reference)
        assert got.keys() == want.keys()
        for key in want:
            assert got[key] == pytest.approx(want[key], rel=1e-5, abs=1e-6), key
    assert fast.counters == reference.counters and fast.counters["actor_updates"] >= 3
    for name in ("actor", "actor_target", "critics", "critics_target"):
        a, b = params(getattr(fast, name)), params(getattr(reference, name))
        for key in b:
            torch.testing.assert_close(a[key], b[key], rtol=1e-5, atol=1e-5)
    assert fast.action_rng.get_state().equal(reference.action_rng.get_state())  # the same noise was drawn
    for t in trainers:
        t.close()


def test_soft_update_moves_each_target_parameter_by_tau():
    torch.manual_seed(0)
    target, source = torch.nn.Linear(4, 3), torch.nn.Linear(4, 3)
    expected = {k: v + 0.1 * (source.state_dict()[k] - v) for k, v in params(target).items()}
    soft_update(target, source, 0.1)
    for k, v in target.state_dict().items():
        torch.testing.assert_close(v, expected[k])


def fill_synthetic(replay, steps, episode_lengths):
    """obs[..., 0] and hidden[..., 0] hold the absolute step, so a sample shows where it came from."""
    W, N = replay.n_worlds, replay.obs.shape[2]
    next_id, episode, age = W, np.arange(W), np.zeros(W, int)
    for a in range(steps):
        length = np.array([episode_lengths[w][(episode[w] // W) % len(episode_lengths[w])] for w in range(W)])
        first = age == 0
        done = age == length - 1
        done[1] &= a != 20  # world 1's episode is cut at step 20 without an end (as at a stage switch)
        cut = (a == 20) & np.array([False, True])
        obs = np.zeros((W, N, replay.obs.shape[3]), np.float32)
        obs[..., 0] = a
        obs[:, :, 1] = np.arange(W)[:, None]
        hidden = np.zeros((W, N, replay.hidden.shape[3]), np.float32)
        hidden[..., 0] = np.where(first, 0.0, a)[:, None]
        alive = np.ones((W, N), bool)
        alive[:, 1:] = a < 50  # the other agents crashed at step 50 and stay out: their steps are never trained on
        replay.add(obs, hidden, first, episode, np.zeros((W, N, 3)), np.zeros((W, N)), np.repeat(done[:, None], N, 1), alive)
        ended = done | cut
        age = np.where(ended, 0, age + 1)
        for w in np.flatnonzero(ended):
            episode[w], next_id = next_id, next_id + 1
    return replay


def test_sequence_sampling_gives_contiguous_windows_with_their_hidden_state_and_resets():
    replay = fill_synthetic(SequenceReplay(2 * 40, 2, 2, 4, 3), steps=70, episode_lengths=[[5, 9, 3], [12, 7]])
    assert replay.oldest == 30 and replay.env_steps == 80
    burn, chunk = 3, 4
    s = replay.sample(np.random.default_rng(0), 400, burn, chunk)
    assert s["obs"].shape == (400, burn + chunk + 1, 2, 4) and s["hidden"].shape == (400, 2, 3)
    assert s["action"].shape == (400, chunk, 2, 3) and s["mask"].shape == (400, chunk, 2)
    chunk_steps = s["obs"][:, burn : burn + chunk, 0, 0]
    assert not s["mask"][..., 1][chunk_steps >= 50].any()  # a crashed agent's steps: masked (death masking)
    np.testing.assert_array_equal(s["mask"][..., 1], s["mask"][..., 0] & (chunk_steps < 50))
    steps = s["obs"][:, :, 0, 0]
    np.testing.assert_array_equal(steps, (s["start"] - burn)[:, None] + np.arange(burn + chunk + 1))  # contiguous
    assert steps.min() >= replay.oldest and steps.max() <= replay.written - 1  # never older than the ring holds
    np.testing.assert_array_equal(s["obs"][:, :, :, 1], np.broadcast_to(s["world"][:, None, None], (400, 8, 2)))
    # the hidden state entering the window is the one stored at its first step (zero at an episode start)
    np.testing.assert_array_equal(s["hidden"][:, :, 0], np.where(s["first"][:, :1], 0.0, steps[:, :1]).repeat(2, 1))
    episode = s["episode"]
    np.testing.assert_array_equal(s["first"][:, 1:], episode[:, 1:] != episode[:, :-1])  # resets where episodes start
    in_chunk = episode[:, burn : burn + chunk]
    mask = s["mask"][..., 0]
    assert (in_chunk[mask] == np.broadcast_to(in_chunk[:, :1], mask.shape)[mask]).all()  # one episode per chunk
    assert (np.diff(mask.astype(int), axis=1) <= 0).all()  # kept steps are a prefix: contiguous from the start
    assert mask[:, 0].mean() > 0.5 and (~mask).any()
    # world 1's episode cut at step 20 has no target for its last step; with the ring at 30..69 it is gone,
    # so check the rule on a ring that still holds it
    young = fill_synthetic(SequenceReplay(2 * 40, 2, 2, 4, 3), steps=30, episode_lengths=[[5, 9, 3], [12, 7]])
    s = young.sample(np.random.default_rng(1), 2000, 0, 1)
    last_of_cut = (s["world"] == 1) & (s["start"] == 20)
    assert last_of_cut.any() and not s["mask"][last_of_cut].any()
    ended = s["done"][:, 0, 0]
    assert s["mask"][ended, 0, 0].all()  # an episode's end is kept: its target needs no next step


def test_off_policy_resume_continues_exactly(tmp_path, short_episodes):
    short_episodes(max_steps=9, obstacles=3)
    per_iteration = 2 * 30
    straight = small_off_policy(tmp_path / "straight", steps=4 * per_iteration)
    straight.train(max_env_steps=4 * per_iteration, progress_bar=False)
    interrupted = small_off_policy(tmp_path / "resumed", steps=4 * per_iteration)
    interrupted.train(max_env_steps=2 * per_iteration, progress_bar=False)
    interrupted.close()
    resumed = OffPolicyTrainer.resume(tmp_path / "resumed")
    assert resumed.progress.env_steps == 2 * per_iteration and resumed.replay.written == 60
    resumed.train(max_env_steps=4 * per_iteration, progress_bar=False)
    assert straight.counters["actor_updates"] > 0
    for name in ("actor", "actor_target", "critics", "critics_target"):
        assert_same(params(getattr(resumed, name)), params(getattr(straight, name)))
    straight.close()
    resumed.close()


def test_an_off_policy_run_goes_on_from_its_checkpoint_without_the_replay(tmp_path, short_episodes):
    """The file kept in git (WITHOUT_REPLAY, copied to checkpoint.pt elsewhere): everything but the replay as saved;
    the replay refills from the current actor, no gradient step until it holds random_warmup_env_steps again, then
    the schedule goes on."""
    import shutil

    from swarmnav.train.offpolicy import WITHOUT_REPLAY

    short_episodes(max_steps=9, obstacles=3)
    per_iteration = 2 * 30
    run = tmp_path / "run"
    first = small_off_policy(run, steps=6 * per_iteration, random_warmup_env_steps=40)
    first.train(max_env_steps=2 * per_iteration, progress_bar=False)
    first.close()
    light, full = torch.load(run / WITHOUT_REPLAY, weights_only=False), torch.load(run / "checkpoint.pt", weights_only=False)
    assert "replay" not in light and "replay" in full
    assert (run / WITHOUT_REPLAY).stat().st_size < (run / "checkpoint.pt").stat().st_size
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    shutil.copy(run / WITHOUT_REPLAY, elsewhere / "checkpoint.pt")
    resumed = OffPolicyTrainer.resume(elsewhere)
    assert resumed.replay.written == 0 and resumed.refill_env_steps == 40
    assert resumed.progress.env_steps == 2 * per_iteration and resumed.counters == first.counters
    for name in ("actor", "critics", "actor_target", "critics_target"):
        assert_same(params(getattr(resumed, name)), params(getattr(first, name)))
    updates = resumed.counters["critic_updates"]
    resumed.iterate()  # 60 env steps: the replay passes 40 at its 20th step per world, then learning resumes
    refilled_at = 40 // 2  # steps per world
    credit = (30 - refilled_at + 1) * 2  # env steps collected from the refilled step on
    assert resumed.refill_env_steps == 0
    assert resumed.counters["critic_updates"] - updates == credit // 4
    resumed.close()


# -- evaluation and the command line --------------------------------------------------------------
def widened_actor_file(tmp_path, algo):
    """A fresh baseline actor file whose output layer is widened, so that the actor steers and its memory matters."""
    config = RMAPPOConfig(k=24) if algo == "rmappo" else RMATD3Config()
    cls = RMAPPOTrainer if algo == "rmappo" else OffPolicyTrainer
    config = dataclasses.replace(config, n_worlds=1, **({} if algo == "rmappo" else {"replay_size": 100}))
    trainer = cls(config, Curriculum("t", (Stage("easy", 1),)), 0, tmp_path, n_uavs=2)
    with torch.no_grad():
        trainer.actor.head.weight.normal_(0, 1.0)
        trainer.actor.core.gru.weight_hh.mul_(3.0)
    return trainer.save_actor(tmp_path / f"{algo}.pt")


@pytest.mark.parametrize("algo", ["rmappo", "rmatd3"])
def test_recurrent_policy_resets_its_memory_per_world(tmp_path, algo):
    """The result does not depend on how many worlds run at once: every episode starts from a zero state."""
    path = widened_actor_file(tmp_path, algo)
    config = scenario_config("easy", uavs=2)
    one = evaluate(RecurrentPolicy(path), config, 4, seed=1_000_000, n_worlds=1).episodes
    three = evaluate(RecurrentPolicy(path), config, 4, seed=1_000_000, n_worlds=3).episodes
    for a, b in zip(one, three, strict=True):
        assert (a.seed, a.steps, list(a.collisions), list(a.arrived)) == (b.seed, b.steps, list(b.collisions), list(b.arrived))
        np.testing.assert_allclose(a.returns, b.returns, rtol=1e-4, atol=1e-3)
    forgetful = RecurrentPolicy(path)
    forgetful.reset = lambda worlds=None: None  # no reset: episode 2 of a world starts with episode 1's memory
    stale = evaluate(forgetful, config, 4, seed=1_000_000, n_worlds=1).episodes
    assert any(not np.allclose(a.returns, b.returns, atol=1e-3) for a, b in zip(one, stale))
    policy = RecurrentPolicy(path)
    graph = build_neighbour_graph(np.random.default_rng(0).uniform(0.5, 1.5, (3, 2, 3)), np.zeros((3, 2, 3)),
                                  np.full((3, 2, 3), 1.0), np.zeros((3, 0, 3)), (6.0, 6.0, 2.0))  # fmt: skip
    policy.act(graph)
    before = policy.hidden.clone()
    policy.reset([1])
    assert not policy.hidden[1].any() and torch.equal(policy.hidden[0], before[0]) and before[1].any()


def test_mappo_and_the_baselines_write_the_same_progress_columns(tmp_path):
    config = build(MAPPOConfig, n_worlds=2, buffer_size=2 * 10 * 5, minibatch_size=50, ppo_epochs=1)
    trainer = MAPPOTrainer(config, Curriculum("t", (Stage("easy", 20),)), 0, tmp_path)
    trainer.train(progress_bar=False)
    trainer.close()
    with (tmp_path / "progress.csv").open() as f:
        assert tuple(next(csv.reader(f))) == PROGRESS_COLUMNS


def test_cli_trains_resumes_and_evaluates_a_baseline(tmp_path):
    run = tmp_path / "run"
    common = ["train", "--algo", "rmatd3", "--curriculum", "none", "--scenario", "easy", "--uavs", "1", "--n-worlds", "2",
              "--seed", "0", "--out", str(run), "--quiet"]  # fmt: skip
    assert main(common + ["--steps", "200"]) == 0
    assert main(common + ["--steps", "200"]) == 2  # the folder already holds a run
    assert main(common + ["--resume"]) == 0  # nothing left to do: the run is complete, and says so by finishing
    with (run / "progress.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0])[: len(PROGRESS_COLUMNS)] == PROGRESS_COLUMNS and rows[-1]["env_steps"] == "200"
    with pytest.raises(SwarmnavError, match="not a swarmnav actor"):
        load_actor(run / "actor.pt")  # the graph-actor tools (export, distil) refuse a recurrent actor
    out = tmp_path / "eval.json"
    assert main(["eval", "--policy", str(run / "actor.pt"), "--scenario", "easy", "--uavs", "1", "--episodes", "3",
                 "--json", str(out), "--quiet"]) == 0  # fmt: skip
    data = json.loads(out.read_text())
    assert {"success_rate", "collision_rate", "average_return", "episodes", "per_episode", "policy"} <= data.keys()
    assert data["episodes"] == 3 and data["trained_env_steps"] == 200
    # an RMAPPO actor file is evaluated by the same command, with its own network class
    rmappo = widened_actor_file(tmp_path, "rmappo")
    assert main(["eval", "--policy", str(rmappo), "--scenario", "easy", "--uavs", "2", "--episodes", "2", "--quiet",
                 "--json", str(tmp_path / "rmappo.json")]) == 0  # fmt: skip


def test_cli_lr_schedule_reaches_the_ppo_configs_and_is_refused_for_off_policy(tmp_path, capsys):
    parse = build_parser().parse_args
    for algo in ("ec-informappo", "rmappo"):
        assert train_config(parse(["train", "--algo", algo, "--out", "x"])).ppo.lr_schedule == "constant"  # the default
        assert train_config(parse(["train", "--algo", algo, "--lr-schedule", "stage", "--out", "x"])).ppo.lr_schedule == "stage"
    assert train_config(parse(["train", "--algo", "rmatd3", "--n-worlds", "4", "--out", "x"])).n_worlds == 4
    assert main(["train", "--algo", "rmaddpg", "--lr-schedule", "stage", "--out", str(tmp_path / "off"), "--quiet"]) == 2
    assert "--lr-schedule is an option of ec-informappo, informappo, rmappo, not rmaddpg" in capsys.readouterr().err
    assert not (tmp_path / "off").exists()


# -- learning ----------------------------------------------------------------------------------
class RandomPolicy:
    name = "random"

    def __init__(self, seed=0):
        self.rng = np.random.default_rng(seed)

    def act(self, graph):
        return self.rng.uniform(-1, 1, graph.self_features.shape[:-1] + (3,))


# One UAV in the easy arena with no obstacle spheres: the walls are what it must avoid (a random policy
# hits them in every episode, the untrained actor's constant drift in about half).
LEARN_K = 8
LEARN_CONFIGS = {
    "rmappo": (build(RMAPPOConfig, n_worlds=16, buffer_size=16 * 50, minibatch_size=200, k=LEARN_K), 100_000),
    **{
        algo: (cls(n_worlds=8, k=LEARN_K, random_warmup_env_steps=2000, steps_per_iteration=50, replay_size=50_000,
                   env_steps_per_gradient_step=4, burn_in=2, chunk_length=5, minibatch_size=256), 30_000)
        for algo, cls in (("rmaddpg", RMADDPGConfig), ("rmatd3", RMATD3Config))
    },
}  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["rmappo", "rmaddpg", "rmatd3"])
def test_short_training_clearly_beats_random_and_the_untrained_actor(tmp_path, short_episodes, algo):
    """A real learning check per baseline (about a minute each on one loaded core): the trained actor must
    beat a random policy by a wide margin and its own initialisation by a clear one, crashing less."""
    short_episodes(max_steps=100, obstacles=0)
    config, env_steps = LEARN_CONFIGS[algo]
    cls = RMAPPOTrainer if algo == "rmappo" else OffPolicyTrainer
    trainer = cls(config, Curriculum("learn", (Stage("easy", env_steps),)), 0, tmp_path, n_uavs=1)
    untrained_path = trainer.save_actor(tmp_path / "untrained.pt")
    actor_path = trainer.train(progress_bar=False)
    trainer.close()
    world = dataclasses.replace(scenario_config("easy", uavs=1), n_obstacles=0)
    trained, untrained = (evaluate(RecurrentPolicy(p), world, 40, seed=1_000_000, k=LEARN_K).summary
                          for p in (actor_path, untrained_path))  # fmt: skip
    random = evaluate(RandomPolicy(), world, 40, seed=1_000_000, k=LEARN_K).summary
    margin = 60 if algo == "rmappo" else 30  # PPO learns to reach the target here; DDPG first learns to stay clear
    # a random UAV crashes into a wall in every episode (one -100 and out): the trained one must not
    assert trained["collision_rate"] < random["collision_rate"] - 50, (trained, random)
    assert trained["average_return"] > random["average_return"] + 100, (trained, random)
    assert trained["average_return"] > untrained["average_return"] + margin, (trained, untrained)
    assert trained["collision_rate"] < untrained["collision_rate"] - 20, (trained, untrained)
