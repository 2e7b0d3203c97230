"""The site grammar, layouts, and Tap (de)serialisation."""

from __future__ import annotations

import json

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

import stplug
from stplug.access import ArgumentResolver, get_path, set_path
from stplug.tap import Layout, Site


@pytest.mark.parametrize(
    ("text", "module", "argument", "keys"),
    [
        ("decoder", "decoder", None, ()),
        ("decoder@query", "decoder", "query", ()),
        ("decoder@0", "decoder", 0, ()),
        ("decoder@enc_data[enc_key_padding_mask]", "decoder", "enc_data", ("enc_key_padding_mask",)),
        ("heads[0][1]", "heads", None, (0, 1)),
        ("[trajectory]", "", None, ("trajectory",)),
        ("planning_decoder.blocks.3", "planning_decoder.blocks.3", None, ()),
        ("a.b@data[reference_line][ids]", "a.b", "data", ("reference_line", "ids")),
    ],
)
def test_site_grammar(text: str, module: str, argument: object, keys: tuple) -> None:
    site = Site.parse(text)
    assert (site.module, site.argument, site.keys) == (module, argument, keys)


@pytest.mark.parametrize(
    "text", ["", "decoder@", "dec oder", "decoder[x", "decoder[a]b", ".decoder", "a..b", "decoder@1x"]
)
def test_bad_sites(text: str) -> None:
    with pytest.raises(stplug.TapError):
        Site.parse(text)


@pytest.mark.parametrize("text", ["r m d", "b b d", "b r-m d", ""])
def test_bad_layouts(text: str) -> None:
    with pytest.raises(stplug.TapError):
        Layout.parse(text)


def test_tap_checks_layouts_against_each_other() -> None:
    with pytest.raises(stplug.TapError, match="end with the feature axis"):
        stplug.Tap(planning=("decoder", "b r m"))
    with pytest.raises(stplug.TapError, match="must equal the planning layout"):
        stplug.Tap(planning=("decoder", "b r m d"), queries=("decoder@query", "b m r d"))
    with pytest.raises(stplug.TapError, match="uses axes \\['k'\\]"):
        stplug.Tap(planning=("decoder", "b r m d"), query_mask=("x", "b k"))
    with pytest.raises(stplug.TapError, match="end with 't c'"):
        stplug.Tap(planning=("decoder", "b r m d"), trajectory=("[traj]", "b r m c t"))
    with pytest.raises(stplug.TapError, match="not query axes"):
        stplug.Tap(planning=("decoder", "b r m d"), unaligned=("s",))
    with pytest.raises(stplug.TapError, match="scene_mask given without a scene"):
        stplug.Tap(planning=("decoder", "b d"), scene_mask=("x", "b n"))


def test_tap_json_round_trip() -> None:
    from stplug.toys import TINY, UpstreamPlutoShaped

    tap = UpstreamPlutoShaped.tap(TINY)
    again = stplug.Tap.from_dict(json.loads(json.dumps(tap.to_dict())))
    assert again == tap
    assert tap.query_axes == ("r", "m") and tap.mode_axes == ("r", "m")
    with pytest.raises(stplug.TapError, match="unknown tap fields \\['plannning'\\]"):
        stplug.Tap.from_dict({"plannning": ["x", "b d"]})


nested = st.recursive(
    st.integers(),
    lambda children: st.one_of(
        st.lists(children, min_size=1, max_size=3),
        st.tuples(children, children),
        st.dictionaries(st.sampled_from(["a", "b", "c"]), children, min_size=1, max_size=3),
    ),
    max_leaves=8,
)


def _paths(value: object, prefix: tuple = ()) -> list[tuple]:
    out = [prefix]
    if isinstance(value, dict):
        for k, v in value.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            out += _paths(v, prefix + (i,))
    return out


@given(nested, st.data())
def test_set_path_replaces_only_that_element(value: object, data: st.DataObject) -> None:
    path = data.draw(st.sampled_from(_paths(value)))
    before = repr(value)
    new = set_path(value, path, "NEW", "test")
    assert get_path(new, path, "test") == "NEW"
    assert repr(value) == before  # the original structure is not mutated
    for other in _paths(value):
        if other[: len(path)] != path and path[: len(other)] != other:
            assert get_path(new, other, "test") == get_path(value, other, "test")


def test_argument_resolution_by_name_and_position() -> None:
    class Module(torch.nn.Module):
        def forward(self, query: torch.Tensor, enc: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
            return query

    resolver = ArgumentResolver(Module())
    q, e = torch.zeros(1), torch.ones(1)
    assert resolver.get(Site.parse("m@enc"), (q, e), {}) is e
    assert resolver.get(Site.parse("m@1"), (q,), {"enc": e}) is e
    assert resolver.get(Site.parse("m@mask"), (q, e), {"mask": q}) is q
    with pytest.raises(stplug.TapError, match="no argument 'encc'.*nearest: \\['enc'\\]"):
        resolver.get(Site.parse("m@encc"), (q, e), {})
    args, kwargs = resolver.set(Site.parse("m@enc"), (q, e), {}, q)
    assert args[1] is q and kwargs == {}
