"""Shared fixtures: the matrix of toy planners and fusions every core test runs over, and registries
restored after every test (a test that registers a fusion, tap, metric or backbone leaves no trace), and
the retry of a torchrun launch whose rank died of a native abort."""

from __future__ import annotations

import re
import subprocess
from collections.abc import Callable, Iterator

import pytest

from stplug import fusion as fusion_registry
from stplug import tap_registry
from stplug.recipes import backbone as backbone_registry
from stplug.sim.metrics import base as metric_registry
from stplug.toys import TOYS, Toy

FUSIONS = ("sum", "attention")
# torchrun's report of a rank killed by SIGABRT: a native abort inside torch (seen once in about forty CI
# runs: "terminate called without an active exception" from gloo, no Python traceback). stplug's own
# failures are Python errors (exit code 1), never this, so such a launch is tried once more; any other
# failure, or a second abort, is the test's failure.
NATIVE_ABORT = re.compile(r"exitcode\s*:\s*-6\b")
TORCHRUN_ATTEMPTS = 2
Launch = Callable[[int], "subprocess.CompletedProcess[str]"]  # attempt number (from 1) -> the finished launch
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


@pytest.fixture
def torchrun_attempts() -> Callable[[Launch], "subprocess.CompletedProcess[str]"]:
    """``attempts(launch)``: ``launch(1)``, and ``launch(2)`` only if a rank of the first died of a native
    abort; the last launch's result. Each attempt should write into its own folders."""

    def attempts(launch: Launch) -> subprocess.CompletedProcess[str]:
        for attempt in range(1, TORCHRUN_ATTEMPTS + 1):
            done = launch(attempt)
            if done.returncode == 0 or not NATIVE_ABORT.search(done.stdout + done.stderr):
                break
        return done

    return attempts
