"""The PlanTF-like planner: one transformer encoder over ego, agent and lane tokens, decoded from the ego token.

    ego token      MLP(v, acc, steer), its state dropped out at random while training (PlanTF's state dropout
                   encoder, against the causal confusion of a planner that reads its own motion)
    agent tokens   MLP over each agent's flattened history (H+1, 7) and size, plus an embedding of its kind
    lane tokens    a PointNet over each lane piece's points (L, 4), plus an MLP of its attributes
    every token    + MLP(x, y, cos, sin of its anchor) + an embedding of its type (ego, agent, lane)
    encoder        `layers` pre-norm transformer blocks over the n = 1 + A + P tokens, padding masked
    modes          PlanTF's multimodal projection: Linear(d -> m d) of the encoded ego token -> (b, m, d),
                   the planning embedding (one per mode; no reference-line axis)
    heads          trajectory MLP (b, m, T, 4) [x, y, cos, sin] and score MLP (b, m) on the mode embeddings;
                   agents' futures (b, A, T, 2) from their encoded tokens (an auxiliary task of phase 1)

Every output is in the ego frame of the inputs.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from einops import rearrange
from torch import Tensor, nn

EGO, AGENT, LANE = 0, 1, 2  # token types
AGENT_KINDS = 4  # stplug.sim's object kinds
HISTORY_FRAMES = 21  # stplug.sim.observation.HISTORY_STEPS + 1: 2 s at 10 Hz and now
AGENT_CHANNELS = 7
LANE_CHANNELS = 4
LANE_ATTRIBUTES = 3
EGO_STATE = 3
ANCHOR = 4
TRAJECTORY_CHANNELS = 4


@dataclass(frozen=True)
class PlanTFConfig:
    d: int = 64
    heads: int = 4
    layers: int = 3
    modes: int = 6
    steps: int = 80  # 8 s at 10 Hz
    dropout: float = 0.1
    state_dropout: float = 0.5  # probability that training hides the ego's acceleration and steering
    ffn_ratio: int = 4

    def to_dict(self) -> dict:
        return asdict(self)


PRESETS = {"tiny": PlanTFConfig(d=32, layers=1, modes=3), "small": PlanTFConfig()}


def mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.GELU(), nn.Linear(d_hidden, d_out))


class PointNet(nn.Module):
    """(..., L, c) points -> (..., d): an MLP per point, max-pooled over the points."""

    def __init__(self, channels: int, d: int) -> None:
        super().__init__()
        self.point = mlp(channels, d, d)
        self.out = nn.Linear(d, d)

    def forward(self, points: Tensor) -> Tensor:
        return self.out(self.point(points).amax(dim=-2))


class EncoderBlock(nn.Module):
    """A pre-norm transformer block: self-attention over the tokens (b, n, d), padding (b, n) masked, then an MLP."""

    def __init__(self, cfg: PlanTFConfig) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(cfg.d)
        self.attention = nn.MultiheadAttention(cfg.d, cfg.heads, dropout=cfg.dropout, batch_first=True)
        self.norm2 = nn.LayerNorm(cfg.d)
        self.ffn = nn.Sequential(
            nn.Linear(cfg.d, cfg.ffn_ratio * cfg.d),
            nn.GELU(),
            nn.Dropout(cfg.dropout),
            nn.Linear(cfg.ffn_ratio * cfg.d, cfg.d),
        )

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:
        h = self.norm1(x)
        x = x + self.attention(h, h, h, key_padding_mask=mask, need_weights=False)[0]
        return x + self.ffn(self.norm2(x))


class SceneEncoder(nn.Module):
    """Tokens (b, n, d) with their padding (b, n) -> the encoded tokens (b, n, d)."""

    def __init__(self, cfg: PlanTFConfig) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(EncoderBlock(cfg) for _ in range(cfg.layers))
        self.norm = nn.LayerNorm(cfg.d)

    def forward(self, tokens: Tensor, mask: Tensor) -> Tensor:
        for block in self.blocks:
            tokens = block(tokens, mask)
        return self.norm(tokens)


class ModeProjection(nn.Module):
    """PlanTF's multimodal projection: the encoded ego token (b, d) -> one embedding per mode (b, m, d)."""

    def __init__(self, cfg: PlanTFConfig) -> None:
        super().__init__()
        self.modes = cfg.modes
        self.proj = nn.Linear(cfg.d, cfg.modes * cfg.d)
        self.norm = nn.LayerNorm(cfg.d)

    def forward(self, ego: Tensor) -> Tensor:
        return self.norm(rearrange(self.proj(ego), "b (m d) -> b m d", m=self.modes))


class PlanTFPlanner(nn.Module):
    """forward(inputs) -> {"trajectory" (b, m, T, 4), "probability" (b, m), "prediction" (b, A, T, 2)} from the
    arrays of stplug_plantf.features (batched)."""

    def __init__(self, cfg: PlanTFConfig = PlanTFConfig()) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.d
        self.ego_encoder = mlp(EGO_STATE, d, d)
        self.agent_encoder = mlp(HISTORY_FRAMES * AGENT_CHANNELS + 2, 2 * d, d)
        self.agent_kind = nn.Embedding(AGENT_KINDS, d)
        self.lane_encoder = PointNet(LANE_CHANNELS, d)
        self.lane_attributes = mlp(LANE_ATTRIBUTES, d, d)
        self.position = mlp(ANCHOR, d, d)
        self.token_type = nn.Embedding(3, d)
        self.encoder = SceneEncoder(cfg)
        self.modes = ModeProjection(cfg)
        self.trajectory_head = mlp(d, 2 * d, cfg.steps * TRAJECTORY_CHANNELS)
        self.score_head = mlp(d, d, 1)
        self.prediction_head = mlp(d, 2 * d, cfg.steps * 2)

    def ego_state(self, state: Tensor) -> Tensor:
        """(b, 3) v, acc, steer; while training, acc and steer are zeroed per row with probability state_dropout."""
        if not self.training or self.cfg.state_dropout == 0:
            return state
        keep = (torch.rand(state.shape[0], 1, device=state.device) >= self.cfg.state_dropout).to(state.dtype)
        return torch.cat([state[:, :1], state[:, 1:] * keep], dim=1)

    def tokens(self, inputs: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """The scene's tokens (b, 1 + A + P, d) and their padding (b, 1 + A + P), True = padding."""
        agents = inputs["agents"]  # (b, A, H+1, 7)
        last = agents[:, :, -1, :4]  # the agents' present x, y, cos, sin
        lanes = inputs["lanes"]  # (b, P, L, 4)
        middle = lanes[:, :, lanes.shape[2] // 2]
        ego = (
            self.ego_encoder(self.ego_state(inputs["ego_state"]))[:, None]
            + self.position(inputs["ego_anchor"])[:, None]
        )
        agent = (
            self.agent_encoder(torch.cat([agents.flatten(2), inputs["agents_size"]], -1))
            + self.agent_kind(inputs["agents_kind"])
            + self.position(last)
        )
        lane = self.lane_encoder(lanes) + self.lane_attributes(inputs["lanes_attr"]) + self.position(middle)
        types = torch.cat(
            [
                lanes.new_full((1,), EGO, dtype=torch.long),
                lanes.new_full((agent.shape[1],), AGENT, dtype=torch.long),
                lanes.new_full((lane.shape[1],), LANE, dtype=torch.long),
            ]
        )
        tokens = torch.cat([ego, agent, lane], 1) + self.token_type(types)
        mask = torch.cat([inputs["agents_mask"].new_zeros(len(ego), 1), inputs["agents_mask"], inputs["lanes_mask"]], 1)
        return tokens, mask

    def forward(self, inputs: dict[str, Tensor]) -> dict[str, Tensor]:
        tokens, mask = self.tokens(inputs)
        encoded = self.encoder(tokens, mask)  # (b, n, d)
        plan = self.modes(encoded[:, 0])  # (b, m, d)
        trajectory = rearrange(self.trajectory_head(plan), "b m (t c) -> b m t c", c=TRAJECTORY_CHANNELS)
        agents = encoded[:, 1 : 1 + inputs["agents"].shape[1]]
        prediction = rearrange(self.prediction_head(agents), "b a (t c) -> b a t c", c=2)
        return {"trajectory": trajectory, "probability": self.score_head(plan).squeeze(-1), "prediction": prediction}
