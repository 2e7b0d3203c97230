"""Shared fixtures: the matrix of toy planners and fusions every core test runs over."""

from __future__ import annotations

import pytest

from stplug.toys import TOYS, Toy

FUSIONS = ("sum", "attention")


@pytest.fixture(params=tuple(TOYS))
def toy(request: pytest.FixtureRequest) -> Toy:
    return TOYS[request.param]


@pytest.fixture(params=FUSIONS)
def fusion(request: pytest.FixtureRequest) -> str:
    return request.param
