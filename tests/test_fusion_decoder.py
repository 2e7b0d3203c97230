"""Fusion modes, the fusion registry and the factorised spatio-temporal decoder."""

from __future__ import annotations

import pytest
import torch

import stplug
from stplug.decoder import SpatioTemporalDecoder
from stplug.fusion import FUSIONS, AttentionFusion, Fusion, SumFusion, build_fusion
from stplug.st_adapter import STAdapter

D = 8


def test_sum_fusion_is_proj_of_concat_with_sum_of_valid_slots() -> None:
    fusion = SumFusion(D, stplug.STConfig(interval=5, window=20))
    q0, slots = torch.randn(6, D), torch.randn(6, 4, D)
    missing = torch.tensor([[False, True, False, True]] * 6)
    expected = fusion.proj(torch.cat([q0, slots[:, 0] + slots[:, 2]], -1))
    assert torch.allclose(fusion(q0, slots, missing), expected, atol=1e-6)


@pytest.mark.parametrize("name", ["sum", "attention"])
def test_missing_slots_do_not_matter(name: str) -> None:
    fusion = build_fusion(D, stplug.STConfig(fusion=name, interval=5, window=20, heads=2)).eval()
    q0, slots = torch.randn(6, D), torch.randn(6, 4, D)
    missing = torch.zeros(6, 4, dtype=torch.bool)
    missing[:, 2:] = True
    other = slots.clone()
    other[:, 2:] = torch.randn(6, 2, D) * 100
    assert torch.allclose(fusion(q0, slots, missing), fusion(q0, other, missing), atol=1e-5)
    assert not torch.allclose(fusion(q0, slots, missing), fusion(q0, other, torch.zeros_like(missing)), atol=1e-3)


def test_attention_fusion_is_registered_and_residual() -> None:
    assert FUSIONS["attention"] is AttentionFusion and FUSIONS["sum"] is SumFusion
    fusion = AttentionFusion(D, stplug.STConfig(fusion="attention", heads=2)).eval()
    with torch.no_grad():
        fusion.attention.out_proj.weight.zero_()
        fusion.attention.out_proj.bias.zero_()
    q0 = torch.randn(3, D)
    assert torch.equal(fusion(q0, torch.randn(3, 2, D), torch.zeros(3, 2, dtype=torch.bool)), q0)


def test_registering_a_new_fusion_by_name() -> None:
    @stplug.register_fusion("latest-only")
    class LatestOnly(Fusion):
        def __init__(self, d_model: int, config: stplug.STConfig) -> None:
            super().__init__(d_model, config)
            self.scale = torch.nn.Parameter(torch.ones(()))

        def forward(self, q0: torch.Tensor, slots: torch.Tensor, missing: torch.Tensor) -> torch.Tensor:
            return q0 + self.scale * slots[:, 0]

    fusion = build_fusion(D, stplug.STConfig(fusion="latest-only"))
    assert isinstance(fusion, LatestOnly)
    with pytest.raises(ValueError, match="already registered"):
        stplug.register_fusion("latest-only")(SumFusion)
    with pytest.raises(TypeError, match="Fusion subclass"):
        stplug.register_fusion("bad")(int)  # type: ignore[arg-type]
    with pytest.raises(stplug.ConfigError, match="unknown fusion 'nope'; registered:.*latest-only"):
        build_fusion(D, stplug.STConfig(fusion="nope"))


def _decoder(axes: tuple[str, ...], scene: bool = True) -> SpatioTemporalDecoder:
    torch.manual_seed(0)
    return SpatioTemporalDecoder(D, D if scene else None, axes, stplug.STConfig(heads=2, dropout=0.0)).eval()


@pytest.mark.parametrize("shape", [(2, 3, 4), (2, 5), (2,)])
def test_decoder_layouts(shape: tuple[int, ...]) -> None:
    axes = ("r", "m")[: len(shape) - 1] if len(shape) > 1 else ()
    decoder = _decoder(axes)
    x = torch.randn(*shape, D)
    out = decoder(x, torch.zeros(shape, dtype=torch.bool), torch.randn(2, 7, D), torch.zeros(2, 7, dtype=torch.bool))
    assert out.shape == x.shape and torch.isfinite(out).all()
    assert len(decoder.layers[0].self_attention) == len(axes)


def test_decoder_ignores_padded_queries_and_scene_tokens() -> None:
    decoder = _decoder(("r", "m"))
    x = torch.randn(2, 3, 4, D)
    padding = torch.zeros(2, 3, 4, dtype=torch.bool)
    padding[:, 2] = True  # the third reference line is padding
    scene = torch.randn(2, 7, D)
    scene_padding = torch.zeros(2, 7, dtype=torch.bool)
    scene_padding[:, 5:] = True
    out = decoder(x, padding, scene, scene_padding)
    x2, scene2 = x.clone(), scene.clone()
    x2[:, 2] = torch.randn(2, 4, D) * 50
    scene2[:, 5:] = torch.randn(2, 2, D) * 50
    out2 = decoder(x2, padding, scene2, scene_padding)
    assert torch.allclose(out[:, :2], out2[:, :2], atol=1e-5)
    all_padded = decoder(x, torch.ones_like(padding), scene, scene_padding)
    assert torch.isfinite(all_padded).all()


def test_decoder_without_scene_has_no_cross_attention() -> None:
    decoder = _decoder(("k",), scene=False)
    assert decoder.layers[0].cross_attention is None
    out = decoder(torch.randn(2, 5, D), torch.zeros(2, 5, dtype=torch.bool))
    assert out.shape == (2, 5, D)


def test_adapter_is_zero_initialised_and_keeps_padded_positions() -> None:
    tap = stplug.Tap(planning=("decoder", "b r m d"))
    adapter = STAdapter(tap, stplug.STConfig(heads=2), D, None)
    q = torch.randn(2, 3, 4, D)
    slots = torch.randn(2, 2, 3, 4, D)
    missing = torch.zeros(2, 2, 3, 4, dtype=torch.bool)
    padding = torch.zeros(2, 3, 4, dtype=torch.bool)
    assert torch.equal(adapter(q, q, padding, slots, missing, None, None), q)
    with torch.no_grad():
        adapter.out.weight.normal_()
    padding[:, 1] = True
    out = adapter(q, q, padding, slots, missing, None, None)
    assert torch.equal(out[:, 1], q[:, 1]) and not torch.allclose(out[:, 0], q[:, 0])
