"""Graph-attention actor and critic of EC-InforMAPPO and InforMAPPO (paper section 2.4).

Each agent's graph is a star: the ego node i and K neighbour slots j carrying
s_j = [x_j, e_ij] (node features then edge features). One attention layer:

    EC-InforMAPPO:  K_ij = W_K s_j,              V_ij = W_V s_j
    InforMAPPO:     K_ij = W_K x_j + W_E e_ij,   V_ij = W_V x_j + W_E e_ij   (TransformerConv)
    Q_i = W_Q h_i,  alpha_ij = softmax_j(Q_i . K_ij / sqrt(d_K)),  h_i <- relu(sum_j alpha_ij V_ij) + h_i

Both K and V are linear in s_j, so the layer is computed in factorised form: the query is
projected into slot space (W_K^T Q_i), the logits are slot . projected query, and the
values are aggregated in slot space before one projection (W_V sum_j alpha_ij s_j). The
result is the formula above exactly, at a fraction of the cost (no per-slot projection to
the hidden width): see docs/TRAINING.md for FLOPs. InforMAPPO is the same layer with the
edge blocks of W_K and W_V tied to one W_E, as in torch_geometric's TransformerConv.

Masked slots get a finite fill before the softmax and zero weight after it, so a fully
masked row aggregates to zero (finite) and the layer exports to ONNX with no scatter op.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from swarmnav.runtime.graph import EDGE_DIM, NODE_DIM, SELF_DIM

_MASK_FILL = -1e9
LOG_STD_MIN, LOG_STD_MAX = -5.0, 1.0
INIT_LOG_STD = -0.5  # a fresh actor's exploration: std 0.61 in u (pre-tanh)


class StarAttention(nn.Module):
    """One ego-centric attention layer over K slots; ``tied_edge=True`` gives TransformerConv semantics."""

    def __init__(
        self, hidden_dim: int, node_dim: int = NODE_DIM, edge_dim: int = EDGE_DIM, tied_edge: bool = False, heads: int = 1
    ):
        super().__init__()
        if hidden_dim % heads:
            raise ValueError(f"hidden_dim {hidden_dim} is not divisible by heads {heads}")
        self.hidden_dim = hidden_dim
        self.heads = heads
        self.node_dim = node_dim
        self.tied_edge = tied_edge
        self.query = nn.Linear(hidden_dim, hidden_dim)
        if tied_edge:
            self.key = nn.Linear(node_dim, hidden_dim)
            self.value = nn.Linear(node_dim, hidden_dim)
            self.edge = nn.Linear(edge_dim, hidden_dim, bias=False)
        else:
            self.key = nn.Linear(node_dim + edge_dim, hidden_dim)
            self.value = nn.Linear(node_dim + edge_dim, hidden_dim)

    def slot_weights(self) -> tuple[torch.Tensor, torch.Tensor]:
        """W_K and W_V as maps from the slot s_j = [x_j, e_ij] to the hidden width."""
        if self.tied_edge:
            return (
                torch.cat([self.key.weight, self.edge.weight], dim=1),
                torch.cat([self.value.weight, self.edge.weight], dim=1),
            )
        return self.key.weight, self.value.weight

    def forward(self, h: torch.Tensor, slots: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """h (B, H) ego state, slots (B, K, S), mask (B, K) bool -> sum_j alpha_ij V_ij (B, H)."""
        w_key, w_value = self.slot_weights()
        q = self.query(h)
        if self.heads == 1:
            q_slot = q @ w_key  # (B, S): Q_i . (W_K s_j) == (W_K^T Q_i) . s_j; Q_i . b_K is constant over j
            logits = torch.einsum("bks,bs->bk", slots, q_slot) / math.sqrt(self.hidden_dim)
            logits = logits.masked_fill(~mask, _MASK_FILL)
            alpha = torch.softmax(logits, dim=-1) * mask
            pooled = torch.einsum("bk,bks->bs", alpha, slots)
            return pooled @ w_value.t() + alpha.sum(-1, keepdim=True) * self.value.bias
        # Multi-head: head n uses rows n*d:(n+1)*d of W_Q, W_K and W_V (d = hidden / heads).
        n, d, s = self.heads, self.hidden_dim // self.heads, slots.shape[-1]
        q_slot = torch.einsum("bnd,nds->bns", q.view(-1, n, d), w_key.view(n, d, s))
        logits = torch.einsum("bks,bns->bnk", slots, q_slot) / math.sqrt(d)
        logits = logits.masked_fill(~mask[:, None, :], _MASK_FILL)
        alpha = torch.softmax(logits, dim=-1) * mask[:, None, :]
        pooled = torch.einsum("bnk,bks->bns", alpha, slots)
        out = torch.einsum("bns,nds->bnd", pooled, w_value.view(n, d, s)) + alpha.sum(-1)[..., None] * self.value.bias.view(n, d)
        return out.reshape(-1, self.hidden_dim)


class GraphEncoder(nn.Module):
    """Ego embedding, then ``layers`` attention layers with the paper's residual update."""

    def __init__(self, hidden_dim: int = 64, layers: int = 2, tied_edge: bool = False, heads: int = 1):
        super().__init__()
        self.embed = nn.Linear(SELF_DIM, hidden_dim)
        self.layers = nn.ModuleList(StarAttention(hidden_dim, tied_edge=tied_edge, heads=heads) for _ in range(layers))

    def forward(
        self, self_features: torch.Tensor, node_features: torch.Tensor, edge_features: torch.Tensor, mask: torch.Tensor
    ) -> torch.Tensor:
        slots = torch.cat([node_features, edge_features], dim=-1)
        h = torch.relu(self.embed(self_features))
        for layer in self.layers:
            h = torch.relu(layer(h, slots, mask)) + h
        return h


def _mlp(sizes: list[int], final_gain: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        linear = nn.Linear(sizes[i], sizes[i + 1])
        last = i == len(sizes) - 2
        nn.init.orthogonal_(linear.weight, gain=final_gain if last else math.sqrt(2))
        nn.init.zeros_(linear.bias)
        layers.append(linear)
        if not last:
            layers.append(nn.Tanh())
    return nn.Sequential(*layers)


class GraphActor(nn.Module):
    """mu = MLP([x_agg_i, o_i]); a = tanh(u), u ~ N(mu, exp(log_std)) with a state-independent log_std."""

    def __init__(
        self, hidden_dim: int = 64, layers: int = 2, tied_edge: bool = False, action_dim: int = 3, heads: int = 1,
        init_log_std: float = INIT_LOG_STD,
    ) -> None:  # fmt: skip
        super().__init__()
        self.encoder = GraphEncoder(hidden_dim, layers, tied_edge, heads)
        self.head = _mlp([hidden_dim + SELF_DIM, hidden_dim, hidden_dim, action_dim], final_gain=0.01)
        self.log_std = nn.Parameter(torch.full((action_dim,), float(init_log_std)))

    def forward(self, self_features, node_features, edge_features, mask) -> torch.Tensor:
        """The mean mu of the pre-tanh Gaussian, (B, action_dim)."""
        h = self.encoder(self_features, node_features, edge_features, mask)
        return self.head(torch.cat([h, self_features], dim=-1))

    def std(self) -> torch.Tensor:
        return self.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX).exp()


class GraphCritic(nn.Module):
    """V_i = MLP([mean over the world's agents of x_agg, x_agg_i]).

    The paper's critic is MLP(mean x_agg); we add the agent's own x_agg because rewards are
    per agent, and one value per world cannot predict five different returns.
    """

    def __init__(self, hidden_dim: int = 64, layers: int = 2, tied_edge: bool = False, heads: int = 1):
        super().__init__()
        self.encoder = GraphEncoder(hidden_dim, layers, tied_edge, heads)
        self.head = _mlp([2 * hidden_dim, hidden_dim, hidden_dim, 1], final_gain=1.0)

    def forward(self, self_features, node_features, edge_features, mask, n_agents: int) -> torch.Tensor:
        """Inputs with agents of one world adjacent, (W * n_agents, ...) -> values (W * n_agents,)."""
        h = self.encoder(self_features, node_features, edge_features, mask)
        per_world = h.view(-1, n_agents, h.shape[-1])
        pooled = per_world.mean(dim=1, keepdim=True).expand_as(per_world)
        return self.head(torch.cat([pooled, per_world], dim=-1)).view(-1)


def gaussian_log_prob(u: torch.Tensor, mu: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """log N(u; mu, std) per dimension (not summed)."""
    return -0.5 * ((u - mu) / std) ** 2 - torch.log(std) - 0.5 * math.log(2 * math.pi)


def squashed_gaussian_log_prob(u: torch.Tensor, mu: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """log pi(a) for a = tanh(u), u ~ N(mu, std): Gaussian log-density minus log|da/du|, summed over dims."""
    log_normal = gaussian_log_prob(u, mu, std)
    # log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), stable for large |u|
    log_det = 2.0 * (math.log(2.0) - u - nn.functional.softplus(-2.0 * u))
    return (log_normal - log_det).sum(-1)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def actor_flops_per_agent(hidden_dim: int, layers: int, k: int, action_dim: int = 3, heads: int = 1) -> int:
    """Multiply-adds x 2 of one actor forward for one agent (matmuls only), in the factorised form."""
    s = NODE_DIM + EDGE_DIM
    macs = SELF_DIM * hidden_dim  # embed
    per_layer = hidden_dim * hidden_dim + hidden_dim * s + 2 * heads * k * s + s * hidden_dim
    macs += layers * per_layer
    macs += (hidden_dim + SELF_DIM) * hidden_dim + hidden_dim * hidden_dim + hidden_dim * action_dim
    return 2 * macs
