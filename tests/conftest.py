"""Shared fixtures: the matrix of toy planners and fusions every core test runs over, and registries
restored after every test (a test that registers a fusion, tap, metric or backbone leaves no trace)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from stplug import fusion as fusion_registry
from stplug import registry as tap_registry
from stplug.recipes import registry as backbone_registry
from stplug.sim.metrics import base as metric_registry
from stplug.toys import TOYS, Toy

FUSIONS = ("sum", "attention")
# The bundled adapter modules register their taps and backbones once, when imported: import them
# before any test snapshots the registries, so that every restore keeps them.
tap_registry.load_entry_points()
backbone_registry.backbone_names()


@pytest.fixture(params=tuple(TOYS))
def toy(request: pytest.FixtureRequest) -> Toy:
    return TOYS[request.param]


@pytest.fixture(params=FUSIONS)
def fusion(request: pytest.FixtureRequest) -> str:
    return request.param


@pytest.fixture(autouse=True)
def restore_registries() -> Iterator[None]:
    fusions = dict(fusion_registry.FUSIONS)
    taps = tap_registry.registered_taps()
    metrics = dict(metric_registry.METRICS)
    backbones = dict(backbone_registry._BACKBONES)
    yield
    fusion_registry.FUSIONS.clear()
    fusion_registry.FUSIONS.update(fusions)
    tap_registry.restore_taps(taps)
    metric_registry.METRICS.clear()
    metric_registry.METRICS.update(metrics)
    backbone_registry._BACKBONES.clear()
    backbone_registry._BACKBONES.update(backbones)
