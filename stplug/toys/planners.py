"""Small planners shaped like real ones, for tests, examples and benchmarks.

They differ the way real planners do:

- PlutoShaped:          "b r m d", decoder called with keyword arguments, dict output.
- UpstreamPlutoShaped:  heads inside the decoder module, planning site on an inner
                        block, scene mask inside a dict argument, a query mask over
                        reference lines and reference-line ids (keys).
- PlanTFShaped:         "b k d" modes, tuple output, positional arguments.
- SingleEmbedding:      one embedding "b d", no scene, bare-tensor trajectory.

Each class has ``TAP`` (its stplug.Tap) and ``CHANNELS``. Inputs are made by
``stplug.toys.toy_data``. Sizes come from ToySize; ``PLUTO_SIZED`` matches
Pluto's shapes (D 128, 4 + 4 layers, 6 x 12 queries, about 200 scene tokens).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from einops import rearrange, repeat
from torch import Tensor, nn

from ..decoder import DecoderLayer
from ..tap import Tap


@dataclass(frozen=True)
class ToySize:
    d: int = 16
    heads: int = 2
    encoder_layers: int = 1
    decoder_layers: int = 1
    refs: int = 3  # reference lines R
    modes: int = 4  # longitudinal modes M (PlanTF: K)
    agents: int = 5
    polylines: int = 6
    points: int = 8  # points per polyline / reference line
    history: int = 5  # agent history steps
    steps: int = 8  # future trajectory steps T
    features: int = 12  # SingleEmbedding's flat input size


TINY = ToySize()
PLUTO_SIZED = ToySize(
    d=128,
    heads=4,
    encoder_layers=4,
    decoder_layers=4,
    refs=6,
    modes=12,
    agents=32,
    polylines=160,
    points=20,
    history=21,
    steps=80,
)

AGENT_CHANNELS = 4  # x, y, vx, vy per history step
EGO_CHANNELS = 4  # x, y, v, yaw rate


def mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.ReLU(), nn.Linear(d_hidden, d_out))


class PointEncoder(nn.Module):
    """PointNet-like: (b, n, p, 2) polylines -> (b, n, d) by a max over points."""

    def __init__(self, d: int) -> None:
        super().__init__()
        self.point = mlp(4, d, d)
        self.out = nn.Linear(d, d)

    def forward(self, polylines: Tensor) -> Tensor:
        rel = polylines - polylines[..., :1, :]
        step = torch.cat([torch.zeros_like(rel[..., :1, :]), rel.diff(dim=-2)], dim=-2)
        return self.out(self.point(torch.cat([rel, step], -1)).amax(dim=-2))


class SceneEncoder(nn.Module):
    """Ego, agent and map tokens through pre-norm transformer layers: (b, n, d)."""

    def __init__(self, size: ToySize) -> None:
        super().__init__()
        d = size.d
        self.ego = mlp(EGO_CHANNELS, d, d)
        self.agents = mlp(size.history * AGENT_CHANNELS, d, d)
        self.map = PointEncoder(d)
        self.type_embedding = nn.Embedding(3, d)
        layer = nn.TransformerEncoderLayer(d, size.heads, 4 * d, dropout=0.0, batch_first=True, norm_first=True)
        self.layers = nn.TransformerEncoder(layer, size.encoder_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d)

    def tokens(self, data: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        ego = self.ego(data["ego"]).unsqueeze(1)
        agents = self.agents(rearrange(data["agents"], "b a h c -> b a (h c)"))
        lanes = self.map(data["map"])
        types = torch.cat(
            [
                torch.zeros(1, dtype=torch.long),
                torch.ones(agents.shape[1], dtype=torch.long),
                torch.full((lanes.shape[1],), 2, dtype=torch.long),
            ]
        ).to(ego.device)
        x = torch.cat([ego, agents, lanes], dim=1) + self.type_embedding(types)
        mask = torch.cat([torch.zeros_like(data["agents_mask"][:, :1]), data["agents_mask"], data["map_mask"]], 1)
        return x, mask

    def forward(self, tokens: Tensor, mask: Tensor) -> Tensor:
        return self.norm(self.layers(tokens, src_key_padding_mask=mask))


class FactorisedDecoder(nn.Module):
    """Pluto's planning decoder body: layers of (across r, across m, cross-attention, FFN)."""

    def __init__(self, size: ToySize, axes: tuple[str, ...] = ("r", "m")) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(
            [DecoderLayer(size.d, size.d, axes, size.heads) for _ in range(size.decoder_layers)]
        )

    def forward(self, query: Tensor, enc: Tensor, mask: Tensor, query_padding: Tensor | None = None) -> Tensor:
        padding = query_padding if query_padding is not None else query.new_zeros(query.shape[:-1], dtype=torch.bool)
        for block in self.blocks:
            query = block(query, padding, enc, mask)
        return query


class TrajectoryHead(nn.Module):
    """(b, ..., d) -> (b, ..., T, C)."""

    def __init__(self, d: int, steps: int, channels: int) -> None:
        super().__init__()
        self.steps, self.channels = steps, channels
        self.net = mlp(d, 2 * d, steps * channels)

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x).unflatten(-1, (self.steps, self.channels))


class PlutoShaped(nn.Module):
    """A Pluto-like planner: lateral x longitudinal queries, factorised decoder, dict output."""

    CHANNELS = "x y cos sin vx vy"
    TAP = Tap(
        planning=("decoder", "b r m d"),
        queries=("decoder@query", "b r m d"),
        scene=("encoder", "b n d"),
        scene_mask=("decoder@mask", "b n"),
        trajectory=("[trajectory]", "b r m t c"),
        score=("[score]", "b r m"),
        trajectory_channels=CHANNELS,
    )

    def __init__(self, size: ToySize = TINY) -> None:
        super().__init__()
        self.size = size
        self.encoder = SceneEncoder(size)
        self.ref_encoder = PointEncoder(size.d)
        self.mode_queries = nn.Parameter(torch.randn(size.modes, size.d) * 0.1)
        self.query_proj = nn.Linear(2 * size.d, size.d)
        self.decoder = FactorisedDecoder(size)
        self.trajectory_head = TrajectoryHead(size.d, size.steps, 6)
        self.score_head = mlp(size.d, size.d, 1)

    def forward(self, data: dict[str, Tensor]) -> dict[str, Tensor]:
        tokens, mask = self.encoder.tokens(data)
        enc = self.encoder(tokens, mask)
        lateral = repeat(self.ref_encoder(data["refs"]), "b r d -> b r m d", m=self.size.modes)
        longitudinal = repeat(self.mode_queries, "m d -> b r m d", b=lateral.shape[0], r=lateral.shape[1])
        query = self.query_proj(torch.cat([lateral, longitudinal], -1))
        plan = self.decoder(query=query, enc=enc, mask=mask)
        return {"trajectory": self.trajectory_head(plan), "score": self.score_head(plan).squeeze(-1)}


class PlanningDecoderWithHeads(nn.Module):
    """Upstream Pluto's shape: queries, blocks and heads in one module, dict arguments."""

    def __init__(self, size: ToySize) -> None:
        super().__init__()
        self.size = size
        self.ref_encoder = PointEncoder(size.d)
        self.mode_queries = nn.Parameter(torch.randn(size.modes, size.d) * 0.1)
        self.query_proj = nn.Linear(2 * size.d, size.d)
        self.blocks = nn.ModuleList(
            [DecoderLayer(size.d, size.d, ("r", "m"), size.heads) for _ in range(size.decoder_layers)]
        )
        self.trajectory_head = TrajectoryHead(size.d, size.steps, 6)
        self.score_head = mlp(size.d, size.d, 1)

    def forward(self, data: dict[str, Tensor], enc_data: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        refs = data["reference_line"]
        padding = repeat(refs["padding"], "b r -> b r m", m=self.size.modes)
        lateral = repeat(self.ref_encoder(refs["points"]), "b r d -> b r m d", m=self.size.modes)
        longitudinal = repeat(self.mode_queries, "m d -> b r m d", b=lateral.shape[0], r=lateral.shape[1])
        q = self.query_proj(torch.cat([lateral, longitudinal], -1))
        for block in self.blocks:
            q = block(q, padding, enc_data["enc_emb"], enc_data["enc_key_padding_mask"])
        trajectory = self.trajectory_head(q)
        score = self.score_head(q).squeeze(-1).masked_fill(padding, -1e4)
        return trajectory, score


class UpstreamPlutoShaped(nn.Module):
    """A planner shaped like upstream Pluto (heads inside the planning decoder)."""

    CHANNELS = "x y cos sin vx vy"

    def __init__(self, size: ToySize = TINY) -> None:
        super().__init__()
        self.size = size
        self.encoder = SceneEncoder(size)
        self.planning_decoder = PlanningDecoderWithHeads(size)

    @classmethod
    def tap(cls, size: ToySize = TINY) -> Tap:
        last = size.decoder_layers - 1
        return Tap(
            planning=(f"planning_decoder.blocks.{last}", "b r m d"),
            queries=("planning_decoder.query_proj", "b r m d"),
            scene=("planning_decoder@enc_data[enc_emb]", "b n d"),
            scene_mask=("planning_decoder@enc_data[enc_key_padding_mask]", "b n"),
            query_mask=("planning_decoder@data[reference_line][padding]", "b r"),
            keys=("planning_decoder@data[reference_line][ids]", "b r"),
            trajectory=("[trajectory]", "b r m t c"),
            score=("[probability]", "b r m"),
            trajectory_channels=cls.CHANNELS,
        )

    def forward(self, data: dict[str, Tensor]) -> dict[str, Tensor]:
        tokens, mask = self.encoder.tokens(data)
        enc = self.encoder(tokens, mask)
        trajectory, score = self.planning_decoder(data, {"enc_emb": enc, "enc_key_padding_mask": mask})
        return {"trajectory": trajectory, "probability": score}


class ModeQueries(nn.Module):
    """PlanTF's mode embeddings: Linear(d -> k d) on the ego token, (b, k, d)."""

    def __init__(self, size: ToySize) -> None:
        super().__init__()
        self.modes = size.modes
        self.proj = nn.Linear(size.d, size.modes * size.d)

    def forward(self, ego: Tensor) -> Tensor:
        return rearrange(self.proj(ego), "b (k d) -> b k d", k=self.modes)


class PlanTFShaped(nn.Module):
    """A PlanTF-like planner: k mode embeddings, tuple output (trajectory, score)."""

    CHANNELS = "x y cos sin"
    TAP = Tap(
        planning=("decoder", "b k d"),
        queries=("decoder@0", "b k d"),
        scene=("encoder", "b n d"),
        scene_mask=("encoder@1", "b n"),
        trajectory=("[0]", "b k t c"),
        score=("[1]", "b k"),
        trajectory_channels=CHANNELS,
    )

    def __init__(self, size: ToySize = TINY) -> None:
        super().__init__()
        self.size = size
        self.encoder = SceneEncoder(size)
        self.mode_queries = ModeQueries(size)
        self.decoder = FactorisedDecoder(size, axes=("k",))
        self.trajectory_head = TrajectoryHead(size.d, size.steps, 4)
        self.score_head = mlp(size.d, size.d, 1)

    def forward(self, data: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        tokens, mask = self.encoder.tokens(data)
        enc = self.encoder(tokens, mask)
        modes = self.mode_queries(enc[:, 0])
        plan = self.decoder(modes, enc, mask)
        return self.trajectory_head(plan), self.score_head(plan).squeeze(-1)


class SingleEmbedding(nn.Module):
    """An MLP planner with one embedding per sample and no scene tokens."""

    CHANNELS = "x y heading"
    TAP = Tap(planning=("body", "b d"), trajectory=("head", "b t c"), trajectory_channels=CHANNELS)

    def __init__(self, size: ToySize = TINY) -> None:
        super().__init__()
        self.size = size
        self.body = nn.Sequential(nn.Linear(size.features, size.d), nn.ReLU(), nn.Linear(size.d, size.d))
        self.head = TrajectoryHead(size.d, size.steps, 3)

    def forward(self, x: Tensor) -> Tensor:
        return self.head(self.body(x))
