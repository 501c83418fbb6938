"""Training math: GAE, the tanh-Gaussian log-probability, the attention layers."""

import numpy as np
import pytest
import torch

from swarmnav.train.mappo import ValueNorm, compute_gae
from swarmnav.train.networks import GraphActor, StarAttention, squashed_gaussian_log_prob


def test_gae_matches_a_hand_computation():
    gamma, lam = 0.9, 0.8
    r = np.array([1.0, 2.0, 3.0])
    v = np.array([0.5, 1.0, 1.5, 2.0])  # v[3] bootstraps
    d = np.array([0.0, 1.0, 0.0])  # the episode ends at step 1; step 2 starts a new one
    adv, ret = compute_gae(r, v, d, gamma, lam)
    delta2 = 3.0 + 0.9 * 2.0 - 1.5
    delta1 = 2.0 + 0.0 - 1.0  # no bootstrap across the episode end
    delta0 = 1.0 + 0.9 * 1.0 - 0.5
    a2 = delta2
    a1 = delta1  # the trace is cut at the end of the episode
    a0 = delta0 + gamma * lam * a1
    np.testing.assert_allclose(adv, [a0, a1, a2])
    np.testing.assert_allclose(ret, adv + v[:3])


def test_tanh_gaussian_log_prob_matches_torch_distributions():
    torch.manual_seed(0)
    mu, std = torch.randn(50, 3), torch.rand(50, 3) + 0.2
    dist = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mu, std), [torch.distributions.transforms.TanhTransform(cache_size=1)]
    )
    u = mu + std * torch.randn(50, 3) * 2
    a = dist.transforms[0](u)  # cache_size=1: log_prob inverts a through the cache, exactly to u
    ours = squashed_gaussian_log_prob(u, mu, std)
    theirs = dist.log_prob(a).sum(-1)
    torch.testing.assert_close(ours, theirs, rtol=1e-4, atol=1e-4)


def test_value_norm_tracks_mean_and_std():
    vn = ValueNorm(beta=0.99)
    for _ in range(2000):
        vn.update(torch.randn(256) * 5 + 3)
    x = torch.tensor([3.0, 8.0])
    torch.testing.assert_close(vn.normalize(x), torch.tensor([0.0, 1.0]), atol=0.1, rtol=0.05)
    torch.testing.assert_close(vn.denormalize(vn.normalize(x)), x)


def naive_attention(layer: StarAttention, h, slots, mask):
    """The paper's formula computed literally: K_ij, V_ij per slot, softmax over unmasked j, per head."""
    w_k, w_v = layer.slot_weights()
    keys = slots @ w_k.t() + layer.key.bias
    values = slots @ w_v.t() + layer.value.bias
    q = layer.query(h)
    d = layer.hidden_dim // layer.heads
    out = torch.zeros_like(h)
    for b in range(h.shape[0]):
        idx = mask[b].nonzero().flatten()
        if len(idx) == 0:
            continue
        for n in range(layer.heads):
            cols = slice(n * d, (n + 1) * d)
            alpha = torch.softmax(keys[b, idx, cols] @ q[b, cols] / np.sqrt(d), dim=0)
            out[b, cols] = (alpha[:, None] * values[b, idx, cols]).sum(0)
    return out


@pytest.mark.parametrize("tied, heads", [(False, 1), (True, 1), (False, 4), (True, 2)])
def test_factorised_attention_equals_the_formula(tied, heads):
    torch.manual_seed(1)
    layer = StarAttention(16, tied_edge=tied, heads=heads)
    h, slots = torch.randn(7, 16), torch.randn(7, 9, 21)
    mask = torch.rand(7, 9) > 0.4
    mask[0] = False  # a fully masked row
    mask[1] = True
    got = layer(h, slots, mask)
    torch.testing.assert_close(got, naive_attention(layer, h, slots, mask), rtol=1e-5, atol=1e-5)
    assert torch.isfinite(got).all() and not got[0].any()


def test_fully_masked_actor_input_gives_finite_actions():
    actor = GraphActor()
    mu = actor(torch.randn(4, 6), torch.randn(4, 24, 14), torch.randn(4, 24, 7), torch.zeros(4, 24, dtype=torch.bool))
    assert torch.isfinite(mu).all()


def import_torch_geometric_nn():
    """torch_geometric 2.8 decorates a few helpers with torch.jit.script, which torch 2.16 removed; TorchScript only
    compiles them, so where it is gone they run as the Python they are (the layer's maths is untouched)."""
    if not hasattr(torch.jit, "script"):
        torch.jit.script = lambda fn=None, *args, **kwargs: fn
    return pytest.importorskip("torch_geometric.nn")


@pytest.mark.parametrize("heads", [1, 4])
def test_informappo_layer_agrees_with_torch_geometric_transformerconv(heads):
    tg = import_torch_geometric_nn()
    torch.manual_seed(2)
    hidden, node_dim, edge_dim = 16, 14, 7
    layer = StarAttention(hidden, node_dim, edge_dim, tied_edge=True, heads=heads)
    conv = tg.TransformerConv((node_dim, hidden), hidden // heads, heads=heads, edge_dim=edge_dim, root_weight=False)
    with torch.no_grad():
        conv.lin_query.weight.copy_(layer.query.weight)
        conv.lin_query.bias.copy_(layer.query.bias)
        conv.lin_key.weight.copy_(layer.key.weight)
        conv.lin_key.bias.copy_(layer.key.bias)
        conv.lin_value.weight.copy_(layer.value.weight)
        conv.lin_value.bias.copy_(layer.value.bias)
        conv.lin_edge.weight.copy_(layer.edge.weight)
    for trial in range(5):
        b, k = 6, 10
        h = torch.randn(b, hidden)
        x_nodes = torch.randn(b, k, node_dim)
        e = torch.randn(b, k, edge_dim)
        mask = torch.rand(b, k) > 0.3
        if trial == 0:
            mask[2] = False  # an ego with no neighbours
        # the same graphs for torch_geometric: source nodes are the unmasked slots, targets the egos
        src_rows, dst = mask.nonzero(as_tuple=True)
        x_src = x_nodes[src_rows, dst]
        edge_index = torch.stack([torch.arange(len(src_rows)), src_rows])
        edge_attr = e[src_rows, dst]
        theirs = conv((x_src, h), edge_index, edge_attr)
        ours = layer(h, torch.cat([x_nodes, e], dim=-1), mask)
        torch.testing.assert_close(ours, theirs, rtol=1e-5, atol=1e-5)
