"""The Pluto-like planner's own planning-decoder layer (owned here, not borrowed from the adapter).

One factorised layer over the query grid Q (b, r, m, d), pre-norm and residual,
in the order of Pluto's planning decoder:

    x = x + Attn(LN(x)) across reference lines r   (for each mode m; padded lines masked)
    x = x + Attn(LN(x)) across modes m             (for each line r)
    x = x + CrossAttn(LN(x), scene, scene_mask)    (all r x m queries at once)
    x = x + FFN(LN(x))

The shipped weights name these parameters; ``checkpoint.py`` maps the names of
the older layout-1 files onto them.
"""

from __future__ import annotations

from einops import rearrange
from torch import Tensor, nn

FFN_RATIO = 4  # hidden width of the feed-forward block, in multiples of d


def _unmask_empty_rows(padding: Tensor) -> Tensor:
    """Key padding (..., n) with fully padded rows un-padded: attention over nothing is NaN,
    and the outputs of such rows are padding themselves."""
    return padding & ~padding.all(dim=-1, keepdim=True)


class PlanningDecoderLayer(nn.Module):
    """See the module docstring. forward(x (b, r, m, d), padding (b, r, m), scene (b, n, d), scene_padding (b, n))."""

    def __init__(self, d: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.lateral_attention = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)
        self.longitudinal_attention = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)
        self.lateral_norm = nn.LayerNorm(d)
        self.longitudinal_norm = nn.LayerNorm(d)
        self.scene_attention = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)
        self.scene_norm = nn.LayerNorm(d)
        self.ffn_norm = nn.LayerNorm(d)
        self.ffn = nn.Sequential(
            nn.Linear(d, FFN_RATIO * d), nn.GELU(), nn.Dropout(dropout), nn.Linear(FFN_RATIO * d, d)
        )
        self.dropout = nn.Dropout(dropout)

    def _along(
        self, x: Tensor, padding: Tensor, attention: nn.MultiheadAttention, norm: nn.LayerNorm, axis: str, other: str
    ) -> Tensor:
        """x + attention along ``axis`` ("r" or "m"), the ``other`` axis folded into the batch."""
        h = rearrange(norm(x), f"b r m d -> (b {other}) {axis} d")
        key_padding = _unmask_empty_rows(rearrange(padding, f"b r m -> (b {other}) {axis}"))
        h, _ = attention(h, h, h, key_padding_mask=key_padding, need_weights=False)
        return x + self.dropout(rearrange(h, f"(b {other}) {axis} d -> b r m d", b=x.shape[0]))

    def forward(self, x: Tensor, padding: Tensor, scene: Tensor, scene_padding: Tensor) -> Tensor:
        x = self._along(x, padding, self.lateral_attention, self.lateral_norm, "r", "m")
        x = self._along(x, padding, self.longitudinal_attention, self.longitudinal_norm, "m", "r")
        flat = rearrange(self.scene_norm(x), "b r m d -> b (r m) d")
        h, _ = self.scene_attention(
            flat, scene, scene, key_padding_mask=_unmask_empty_rows(scene_padding), need_weights=False
        )
        x = x + self.dropout(h.reshape(x.shape))
        return x + self.dropout(self.ffn(self.ffn_norm(x)))
