"""The PGP-like planner: lane-graph encoding, a traversal policy, sampled traversals, a latent decoder, K-means.

    target   = target_encoder(target history)                  (b, d)   Linear + GRU
    agents   = agent_encoder(neighbour histories)              (b, A, d)
    nodes    = node_encoder(node poses)                        (b, N, d)
    nodes    = agent_node_attention(nodes, [target, agents])   (b, N, d)   links within 10 m
    nodes    = graph_layers(nodes, successor + proximal edges) (b, N, d)   two graph-attention layers
    context  = target_context(target, nodes)                   (b, d)     the target after attending to the graph:
                                                                          the planning embedding stplug taps
    log_pi   = policy(context, nodes, edges)                   (b, N, E + 1)  (+ the terminal edge)
    paths    = sample(log_pi, init_nodes)                      (b, S, L + 1)  S traversals of <= L edges
    agg      = aggregator(context, nodes, paths)               (b, S, 2 d)
    samples  = decoder(agg, z ~ N(0, I))                       (b, S, T, 2)
    modes    = kmeans(samples)                                 (b, K, T, 2), probabilities (b, K) from cluster sizes

Inference (eval mode, no gradients recorded): ``cfg.samples`` traversals, drawn with a generator seeded
with ``cfg.sample_seed`` at every call, so a frozen planner plans the same for the same inputs and a
wrapped one draws the same numbers as the backbone (identity at init is exact). Learning (training
mode, or gradients recorded, as when stplug fine-tunes the retrained decoder of a frozen planner):
``cfg.train_samples`` traversals from torch's global generator.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .features import AGENT_CHANNELS, NONE, POSE_CHANNELS, PROXIMAL, SUCCESSOR, TARGET_CHANNELS

EDGE_TYPES = 3  # NONE / SUCCESSOR / PROXIMAL
NEG_INF = float("-inf")


@dataclass(frozen=True)
class PGPConfig:
    d_model: int = 32
    d_embed: int = 16  # the Linear before each GRU
    samples: int = 1000  # traversals sampled at inference
    train_samples: int = 200  # traversals sampled in training mode
    max_steps: int = 15  # edges per traversal at most
    latent: int = 5  # z dimensions
    decoder_hidden: int = 128
    future_steps: int = 12  # 6 s at 0.5 s
    modes: int = 10  # K
    kmeans_iterations: int = 10
    sample_seed: int = 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)


PRESETS = {"small": PGPConfig(), "commonroad": PGPConfig(samples=500)}


class SequenceEncoder(nn.Module):
    """Linear + ReLU + GRU over (n, T, c) -> the hidden state after each sequence's last valid step (n, d)."""

    def __init__(self, channels: int, d_embed: int, d_model: int) -> None:
        super().__init__()
        self.embed = nn.Linear(channels, d_embed)
        self.gru = nn.GRU(d_embed, d_model, batch_first=True)

    def forward(self, x: Tensor, padding: Tensor | None = None) -> Tensor:
        """x (n, T, c); padding (n, T) True = padded (valid steps first) -> (n, d)."""
        out, last = self.gru(F.relu(self.embed(x)))
        if padding is None:
            return last[0]
        length = (~padding).sum(-1).clamp(min=1)
        return out[torch.arange(len(out), device=out.device), length - 1]


def masked_attention(query: Tensor, keys: Tensor, values: Tensor, mask: Tensor) -> Tensor:
    """Single-head scaled dot-product attention; query (..., d), keys/values (..., K, d), mask (..., K)
    True = attend. Rows with nothing to attend to give 0."""
    logits = (keys @ query.unsqueeze(-1)).squeeze(-1) / keys.shape[-1] ** 0.5
    logits = logits.masked_fill(~mask, NEG_INF)
    weight = torch.softmax(logits, dim=-1).nan_to_num(0.0)
    return (weight.unsqueeze(-2) @ values).squeeze(-2)


class AttendAndMix(nn.Module):
    """Single-head attention projections and Linear(2 d -> d) of [query, attended] (with a ReLU)."""

    def __init__(self, d: int) -> None:
        super().__init__()
        self.q, self.k, self.v = nn.Linear(d, d), nn.Linear(d, d), nn.Linear(d, d)
        self.mix = nn.Linear(2 * d, d)

    def mixed(self, query: Tensor, attended: Tensor) -> Tensor:
        return F.relu(self.mix(torch.cat([query, attended], -1)))


class AgentNodeAttention(AttendAndMix):
    """Each node attends to the agents linked to it."""

    def forward(self, nodes: Tensor, agents: Tensor, links: Tensor) -> Tensor:
        """nodes (b, N, d), agents (b, 1 + A, d), links (b, N, 1 + A) -> (b, N, d)."""
        k = self.k(agents).unsqueeze(1).expand(-1, nodes.shape[1], -1, -1)
        v = self.v(agents).unsqueeze(1).expand(-1, nodes.shape[1], -1, -1)
        return self.mixed(nodes, masked_attention(self.q(nodes), k, v, links))


def gather_nodes(nodes: Tensor, index: Tensor) -> Tensor:
    """nodes (b, N, d), index (b, ...) (-1 allowed: gives node 0) -> (b, ..., d)."""
    b, _, d = nodes.shape
    flat = index.clamp(min=0).reshape(b, -1)
    return torch.gather(nodes, 1, flat.unsqueeze(-1).expand(-1, -1, d)).reshape(*index.shape, d)


class GraphAttention(nn.Module):
    """One graph-attention layer: each node attends to itself and its successor and proximal neighbours."""

    def __init__(self, d: int) -> None:
        super().__init__()
        self.q, self.k, self.v = nn.Linear(d, d), nn.Linear(d, d), nn.Linear(d, d)
        self.out = nn.Linear(d, d)

    def forward(self, nodes: Tensor, edges: Tensor, edge_type: Tensor) -> Tensor:
        """nodes (b, N, d); edges, edge_type (b, N, E) -> (b, N, d) (residual)."""
        neighbours = gather_nodes(nodes, edges)  # (b, N, E, d)
        keys = torch.cat([nodes.unsqueeze(2), neighbours], 2)  # (b, N, 1 + E, d)
        mask = torch.cat([torch.ones_like(edge_type[..., :1], dtype=torch.bool), edge_type != NONE], -1)
        attended = masked_attention(self.q(nodes), self.k(keys), self.v(keys), mask)
        return nodes + F.relu(self.out(attended))


class TargetContext(AttendAndMix):
    """The target encoding after attending to the lane graph."""

    def forward(self, target: Tensor, nodes: Tensor, node_mask: Tensor) -> Tensor:
        """target (b, d), nodes (b, N, d), node_mask (b, N) True = padding -> (b, d)."""
        return self.mixed(target, masked_attention(self.q(target), self.k(nodes), self.v(nodes), ~node_mask))


class Policy(nn.Module):
    """Log-probabilities of each node's outgoing edges and its terminal edge: (b, N, E + 1)."""

    def __init__(self, d: int, hidden: int = 32) -> None:
        super().__init__()
        self.edge = nn.Sequential(nn.Linear(3 * d + EDGE_TYPES, hidden), nn.ReLU(), nn.Linear(hidden, 1))
        self.terminal = nn.Sequential(nn.Linear(2 * d, hidden), nn.ReLU(), nn.Linear(hidden, 1))

    def forward(self, context: Tensor, nodes: Tensor, edges: Tensor, edge_type: Tensor, node_mask: Tensor) -> Tensor:
        b, n, e = edges.shape
        ctx = context[:, None, None].expand(-1, n, e, -1)
        src = nodes.unsqueeze(2).expand(-1, -1, e, -1)
        dst = gather_nodes(nodes, edges)
        kind = F.one_hot(edge_type, EDGE_TYPES).to(nodes.dtype)
        edge_logits = (
            self.edge(torch.cat([ctx, src, dst, kind], -1)).squeeze(-1).masked_fill(edge_type == NONE, NEG_INF)
        )
        terminal = self.terminal(torch.cat([context[:, None].expand(-1, n, -1), nodes], -1))
        logits = torch.cat([edge_logits, terminal], -1)
        logits = logits.masked_fill(node_mask[..., None], 0.0)  # padded nodes: any edge (never visited)
        return torch.log_softmax(logits, dim=-1)


def sample_traversals(
    log_pi: Tensor, edges: Tensor, init_nodes: Tensor, samples: int, max_steps: int, generator: torch.Generator | None
) -> tuple[Tensor, Tensor]:
    """Traversals drawn from the policy, all samples of all rows at once.

    log_pi (b, N, E + 1); edges (b, N, E); init_nodes (b, N) bool -> nodes (b, S, L + 1), valid (b, S, L + 1).
    A traversal starts at a uniformly drawn initial node, then follows sampled edges until the terminal edge
    (column E) or ``max_steps`` edges; its later steps repeat its last node and are invalid.
    """
    b, n, e1 = log_pi.shape
    rows = torch.arange(b, device=log_pi.device)[:, None].expand(-1, samples)
    start_weight = init_nodes.to(log_pi.dtype) + (~init_nodes.any(-1, keepdim=True)).to(log_pi.dtype)
    current = torch.multinomial(start_weight, samples, replacement=True, generator=generator)  # (b, S)
    nodes, valid = [current], [torch.ones_like(current, dtype=torch.bool)]
    alive = torch.ones_like(current, dtype=torch.bool)
    probs = log_pi.detach().exp()
    for _ in range(max_steps):
        choice = torch.multinomial(
            probs[rows, current].reshape(-1, e1), 1, replacement=True, generator=generator
        ).reshape(b, samples)
        stop = choice == e1 - 1
        nxt = edges[rows, current, choice.clamp(max=e1 - 2)]
        alive = alive & ~stop & (nxt >= 0)
        current = torch.where(alive, nxt, current)
        nodes.append(current)
        valid.append(alive)
    return torch.stack(nodes, -1), torch.stack(valid, -1)


class Aggregator(nn.Module):
    """Attention of the target context over the nodes of each traversal -> [context, attended] (b, S, 2 d).

    Computed as weights over the N nodes per sample (a node visited twice counts once), then one matmul."""

    def __init__(self, d: int) -> None:
        super().__init__()
        self.q, self.k, self.v = nn.Linear(d, d), nn.Linear(d, d), nn.Linear(d, d)

    def forward(self, context: Tensor, nodes: Tensor, paths: Tensor, valid: Tensor) -> Tensor:
        b, n, d = nodes.shape
        on_path = torch.zeros(b, paths.shape[1], n, dtype=torch.bool, device=nodes.device)
        on_path.scatter_(2, torch.where(valid, paths, paths[..., :1]), True)  # invalid steps: the start again
        logits = (self.k(nodes) @ self.q(context).unsqueeze(-1)).squeeze(-1) / d**0.5  # (b, N)
        weight = torch.softmax(logits[:, None].expand(-1, paths.shape[1], -1).masked_fill(~on_path, NEG_INF), -1)
        attended = weight @ self.v(nodes)  # (b, S, d)
        return torch.cat([context[:, None].expand(-1, paths.shape[1], -1), attended], -1)


OUTPUT_SCALE = 10.0  # m per unit of the decoder's output: futures span tens of metres


class LatentDecoder(nn.Module):
    """MLP([aggregated, z]) -> future positions (b, S, T, 2), OUTPUT_SCALE m per output unit."""

    def __init__(self, d_in: int, latent: int, hidden: int, steps: int) -> None:
        super().__init__()
        self.steps = steps
        self.mlp = nn.Sequential(
            nn.Linear(d_in + latent, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, steps * 2),
        )

    def forward(self, aggregated: Tensor, z: Tensor) -> Tensor:
        out = self.mlp(torch.cat([aggregated, z], -1)) * OUTPUT_SCALE
        return out.reshape(*out.shape[:-1], self.steps, 2)


def kmeans(points: Tensor, k: int, iterations: int) -> tuple[Tensor, Tensor]:
    """Batched Lloyd's K-means: points (b, S, F) -> centres (b, K, F) (means of their members, so
    differentiable in the points) and sizes (b, K), after ``iterations`` + 1 assignment steps.
    Initial centres: the samples at evenly spaced indices (the samples are i.i.d., so this is a
    random initialisation); an empty cluster keeps its previous centre. No Python loop over rows
    or samples."""
    b, s, f = points.shape
    start = torch.linspace(0, s - 1, k, device=points.device).round().long()
    fixed = points.detach()
    centres = fixed[:, start]

    def update(values: Tensor, centres: Tensor) -> tuple[Tensor, Tensor]:
        one_hot = F.one_hot(torch.cdist(fixed, centres).argmin(-1), k).to(points.dtype)  # (b, S, K)
        sizes = one_hot.sum(1)  # (b, K)
        means = (one_hot.transpose(1, 2) @ values) / sizes.clamp(min=1)[..., None]
        return torch.where(sizes[..., None] > 0, means, centres), sizes

    for _ in range(iterations):
        centres, _ = update(fixed, centres)
    return update(points, centres)  # the last assignment's means, differentiable in the points


class PGPPlanner(nn.Module):
    """The PGP-like model; forward(batch of build_features tensors) -> a dict (see ``forward``)."""

    def __init__(self, cfg: PGPConfig = PGPConfig()) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.target_encoder = SequenceEncoder(TARGET_CHANNELS, cfg.d_embed, d)
        self.agent_encoder = SequenceEncoder(AGENT_CHANNELS, cfg.d_embed, d)
        self.node_encoder = SequenceEncoder(POSE_CHANNELS, cfg.d_embed, d)
        self.agent_node_attention = AgentNodeAttention(d)
        self.graph_layers = nn.ModuleList([GraphAttention(d), GraphAttention(d)])
        self.target_context = TargetContext(d)
        self.policy = Policy(d)
        self.aggregator = Aggregator(d)
        self.decoder = LatentDecoder(2 * d, cfg.latent, cfg.decoder_hidden, cfg.future_steps)

    @property
    def learning(self) -> bool:
        """Training mode or gradients recorded: fewer samples, from the global generator."""
        return self.training or torch.is_grad_enabled()

    def forward(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """-> trajectory (b, K, T, 2) and probability (b, K), most probable first; samples (b, S, T, 2);
        log_pi (b, N, E + 1); paths, paths_valid (b, S, L + 1); context (b, d)."""
        cfg = self.cfg
        b, a = batch["agents"].shape[:2]
        n, p = batch["nodes"].shape[1:3]
        target = self.target_encoder(batch["target"])
        agents = self.agent_encoder(batch["agents"].flatten(0, 1)).reshape(b, a, -1)
        nodes = self.node_encoder(batch["nodes"].flatten(0, 1), batch["poses_mask"].flatten(0, 1)).reshape(b, n, -1)
        everyone = torch.cat([target[:, None], agents], 1)
        links = (
            batch["links"]
            & torch.cat([torch.ones_like(batch["agents_mask"][:, :1]), ~batch["agents_mask"]], 1)[:, None]
        )
        nodes = self.agent_node_attention(nodes, everyone, links)
        for layer in self.graph_layers:
            nodes = layer(nodes, batch["edges"], batch["edge_type"])
        node_mask = batch["nodes_mask"]
        context = self.target_context(target, nodes, node_mask)
        log_pi = self.policy(context, nodes, batch["edges"], batch["edge_type"], node_mask)
        generator = None if self.learning else torch.Generator(device=context.device).manual_seed(cfg.sample_seed)
        samples = cfg.train_samples if self.learning else cfg.samples
        paths, paths_valid = sample_traversals(
            log_pi, batch["edges"], batch["init_nodes"] & ~node_mask, samples, cfg.max_steps, generator
        )
        aggregated = self.aggregator(context, nodes, paths, paths_valid)
        z = torch.randn(b, samples, cfg.latent, generator=generator, device=context.device, dtype=context.dtype)
        futures = self.decoder(aggregated, z)  # (b, S, T, 2)
        centres, sizes = kmeans(futures.flatten(2), cfg.modes, cfg.kmeans_iterations)
        order = sizes.argsort(dim=1, descending=True, stable=True)
        centres = torch.gather(centres, 1, order[..., None].expand_as(centres))
        probability = torch.gather(sizes, 1, order) / samples
        return {
            "trajectory": centres.reshape(b, cfg.modes, cfg.future_steps, 2),
            "probability": probability,
            "samples": futures,
            "log_pi": log_pi,
            "paths": paths,
            "paths_valid": paths_valid,
            "context": context,
        }


__all__ = ["PGPConfig", "PGPPlanner", "PRESETS", "kmeans", "sample_traversals", "SUCCESSOR", "PROXIMAL"]
