"""What real planners do that toy ones do not (found attaching to upstream Pluto's own code with a tap only):
tuple outputs, calls that skip the planning module, in-place edits of tapped tensors, methods of their own,
checkpoints with their own keys, argument planning sites read by several heads, and dropped or repeated calls."""

from __future__ import annotations

import pytest
import torch
from torch import nn

import stplug
from stplug.model import PlanningSiteWarning
from stplug.testing import max_abs_diff, randomise_adapter

D, MODES, STEPS = 8, 3, 5


class Decoder(nn.Module):
    def __init__(self, returns_tuple: bool) -> None:
        super().__init__()
        self.mix = nn.Linear(D, D)
        if returns_tuple:  # its last layer has 1 output feature: a size guessed from it is wrong
            self.attention_weights = nn.Linear(D, 1)
        self.returns_tuple = returns_tuple

    def forward(self, q: torch.Tensor) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        x = self.mix(q)
        return (x, self.attention_weights(x)) if self.returns_tuple else x


class ScoreHead(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.linear = nn.Linear(D, 1)

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        return self.linear(q)[..., 0]  # (b, m)


class Planner(nn.Module):
    """scene (b, n, 4) -> 3 candidates; skips its decoder when batch['skip'] (as upstream Pluto with no reference
    line), masks scores in place (as upstream Pluto's masked_fill_), and has a method of its own."""

    def __init__(self, returns_tuple: bool = False, shared_heads: bool = False, placeholder: bool = False) -> None:
        super().__init__()
        self.placeholder = placeholder  # a skipped call returns a one-row trajectory instead of None
        self.encoder = nn.Linear(4, D)
        self.queries = nn.Parameter(torch.randn(MODES, D))
        self.decoder = Decoder(returns_tuple)
        self.trajectory_head = nn.Linear(D, STEPS * 2)
        self.score_head = ScoreHead()
        self.shared_heads = shared_heads

    def get_list_of_required_feature(self) -> list[str]:
        return ["scene"]

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor | None]:
        tokens = self.encoder(batch["scene"])
        if bool(batch.get("skip", torch.tensor(False))):
            return {"trajectory": torch.zeros(1, MODES, STEPS, 2) if self.placeholder else None, "score": None}
        q = self.queries[None] + tokens.mean(dim=1, keepdim=True)
        decoded = self.decoder(q)
        q = decoded[0] if isinstance(decoded, tuple) else decoded
        trajectory = self.trajectory_head(q)
        score = self.score_head(q if self.shared_heads else q.clone())  # shared: both heads read one tensor
        score.masked_fill_(score < -1e9, float("-inf"))  # an in-place edit after the site was read
        score.mul_(2.0)
        return {"trajectory": trajectory.unflatten(-1, (STEPS, 2)), "score": score}


def tap(planning: str = "decoder") -> stplug.Tap:
    return stplug.Tap(
        planning=(planning, "b m d"),
        scene=("encoder", "b n d"),
        trajectory=("[trajectory]", "b m t c"),
        score=("score_head", "b m"),
        trajectory_channels="x y",
    )


def batch(seed: int, skip: bool = False, rows: int = 2) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {"scene": torch.randn(rows, 6, 4, generator=g), "skip": torch.tensor(skip)}


def test_a_tuple_planning_site_says_which_accessor_to_add() -> None:
    torch.manual_seed(0)
    planner = Planner(returns_tuple=True).eval()
    with pytest.raises(stplug.TapError, match=r"decoder\[0\]"):
        model = stplug.attach(planner, tap("decoder"), stplug.STConfig(heads=2))
        model(batch(0))
    model = stplug.attach(Planner(returns_tuple=True).eval(), tap("decoder[0]"), example=batch(0))
    assert model.d_model == D


def test_skipped_calls_pass_through_and_keep_the_slots_aligned() -> None:
    torch.manual_seed(0)
    planner = Planner().eval()
    with pytest.raises(stplug.TapError, match="never reached in this call.*skipped_calls='pass'"):
        stplug.attach(planner, tap(), stplug.STConfig(heads=2))(batch(0, skip=True))
    model = stplug.attach(Planner().eval(), tap(), stplug.STConfig(heads=2, interval=2, window=4, skipped_calls="pass"))
    randomise_adapter(model)
    with torch.no_grad(), model.streams(["a", "b"]):
        model(batch(1))
        first = model.captured.planning.clone()
        skipped = model(batch(2, skip=True))
        assert skipped == {"trajectory": None, "score": None} and model.captured is None
        third = model(batch(3))
        third_planning = model.captured.planning.clone()
    # at the third call the past slot (2 calls back) is the first call's frame, not shifted by the skip
    with torch.no_grad(), model.replay({-2: batch(1)}):
        expected = model(batch(3))
    assert max_abs_diff(third, expected) == 0.0
    assert model.pool.lookup(["a"], [-2])[0][0] is None  # the skipped step is an empty frame
    assert torch.equal(model.pool.lookup(["a"], [-1])[0][0].embedding, third_planning[0])
    assert not torch.equal(first, third_planning)


@pytest.mark.parametrize("skipped_calls", ["pass", "error"])
def test_a_skipped_call_whose_later_site_does_not_fit_is_named_as_skipped(skipped_calls: str) -> None:
    """The scene site fires (batch 2), the planner skips its decoder and returns a one-row trajectory: the error
    names the skipped call, the sites read, the site that does not fit and skipped_calls."""
    torch.manual_seed(0)
    config = stplug.STConfig(heads=2, skipped_calls=skipped_calls)  # type: ignore[arg-type]
    model = stplug.attach(Planner(placeholder=True).eval(), tap(), config)
    with pytest.raises(stplug.TapError) as caught, torch.no_grad():
        model(batch(0, skip=True, rows=2))
    message = str(caught.value)
    assert "\n" not in message
    assert message.startswith("this call skipped the planning site 'decoder'"), message
    assert "after reading scene='encoder', and site trajectory='[trajectory]' of the skipped call" in message
    assert "has axis 'b' of size 1, but site scene='encoder' (layout 'b n d') gave 2" in message
    assert f"STConfig.skipped_calls={skipped_calls!r}" in message
    with torch.no_grad():  # the same model still runs calls that reach the decoder
        assert model(batch(1, rows=2))["trajectory"].shape == (2, MODES, STEPS, 2)


def test_a_site_that_does_not_fit_before_the_planning_site_is_its_own_error_when_the_call_reaches_it() -> None:
    torch.manual_seed(0)
    bad = stplug.Tap(planning=("decoder", "b m d"), queries=("decoder@q", "b m d"), scene=("encoder", "b m d"))
    model = stplug.attach(Planner().eval(), bad, stplug.STConfig(heads=2, skipped_calls="pass"))
    with pytest.raises(
        stplug.TapError,
        match=r"^site queries='decoder@q' .* axis 'm' of size 3, but site scene='encoder' \(layout 'b m d'\) gave 6$",
    ):
        model(batch(0))


def test_in_place_edits_after_the_site_do_not_change_what_was_captured() -> None:
    torch.manual_seed(0)
    planner = Planner().eval()
    model = stplug.attach(planner, tap(), stplug.STConfig(heads=2))
    with torch.no_grad():
        out = model(batch(4))
        head = planner.score_head(model.captured.adapted)  # what the head produced, before the planner's mul_
    assert torch.equal(model.captured.score, head)
    assert torch.allclose(out["score"], 2 * head)


def test_training_through_a_site_the_planner_edits_in_place() -> None:
    torch.manual_seed(0)
    model = stplug.attach(Planner().eval(), tap(), stplug.STConfig(heads=2))
    randomise_adapter(model)
    model.train()
    model(batch(5))
    model.captured.score.sum().backward()  # no "modified by an inplace operation" error
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.adapter.parameters())


def test_the_wrapper_stands_where_the_planner_stood() -> None:
    torch.manual_seed(0)
    planner = Planner().eval()
    model = stplug.attach(planner, tap(), stplug.STConfig(heads=2))
    assert model.get_list_of_required_feature() == ["scene"]
    with pytest.raises(
        AttributeError, match="neither the STModel nor its planner \\(Planner\\) has an attribute 'nope'"
    ):
        model.nope  # noqa: B018
    checkpoint = Planner().state_dict()
    for keys in (checkpoint, {f"planner.{k}": v for k, v in checkpoint.items()}):
        model.load_planner_state_dict(keys)
        assert all(torch.equal(planner.state_dict()[k], v) for k, v in checkpoint.items())
    assert not any(p.requires_grad for p in planner.parameters())  # still frozen
    with pytest.raises(RuntimeError, match="Missing key"):
        model.load_planner_state_dict({"encoder.weight": checkpoint["encoder.weight"]})


def test_an_argument_planning_site_read_by_other_heads_warns() -> None:
    torch.manual_seed(0)
    model = stplug.attach(
        Planner(shared_heads=True).eval(),
        stplug.Tap(
            planning=("trajectory_head@0", "b m d"),
            scene=("encoder", "b n d"),
            trajectory=("[trajectory]", "b m t c"),
            trajectory_channels="x y",
        ),
        stplug.STConfig(heads=2),
    )
    with pytest.warns(PlanningSiteWarning, match=r"argument of 'trajectory_head', but \['score_head'\]"):
        model(batch(6))
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model(batch(7))  # checked once
        stplug.attach(Planner().eval(), tap(), stplug.STConfig(heads=2))(batch(6))  # an output site: no warning


def _timed(model: stplug.STModel, schedule: list[tuple[float, int]]) -> dict:
    """Call the model once per (t, batch seed) of ``schedule`` in timed streams a, b; the last call's output."""
    out: dict = {}
    for t, seed in schedule:
        with model.streams(["a", "b"], t=t):
            out = model(batch(seed))
    model.end_streams(["a", "b"])
    return out


@pytest.mark.parametrize(
    ("schedule", "past_seed"),
    [
        (
            [(0.0, 10), (0.2, 11), (0.4, 12)],
            11,
        ),  # dropped calls at 0.1 and 0.3: 0.2 s back from 0.4 is the frame of 0.2
        ([(0.0, 20), (0.1, 21), (0.1, 22), (0.2, 23)], 20),  # a repeated call at 0.1: 0.2 s back from 0.2 is 0.0's
        ([(0.0, 30), (0.35, 31)], None),  # no frame within half a step of 0.15: masked, as at an episode's start
    ],
)
def test_timed_streams_place_frames_by_time_when_calls_are_dropped_or_repeated(
    schedule: list[tuple[float, int]], past_seed: int | None
) -> None:
    torch.manual_seed(0)
    model = stplug.attach(Planner().eval(), tap(), stplug.STConfig(heads=2, interval=2, window=4, dt=0.1))
    randomise_adapter(model)
    with torch.no_grad():
        timed = _timed(model, schedule)
        last = batch(schedule[-1][1])
        if past_seed is None:
            expected = model(last)  # no history: the default "current"
        else:
            with model.replay({-2: batch(past_seed)}):
                expected = model(last)
    assert max_abs_diff(timed, expected) == 0.0


def test_timed_stream_errors() -> None:
    torch.manual_seed(0)
    model = stplug.attach(Planner().eval(), tap(), stplug.STConfig(heads=2, interval=2, window=4))
    with torch.no_grad():
        with model.streams(["a"], t=1.0):
            model(batch(0, rows=1))
        with pytest.raises(ValueError, match="t=0.5 after t=1.0"), model.streams(["a"], t=0.5):
            model(batch(0, rows=1))
        with pytest.raises(ValueError, match="without times before|with times before"), model.streams(["a"]):
            model(batch(0, rows=1))
        with pytest.raises(ValueError, match="one finite time"):
            with model.streams(["a", "b"], t=[0.0, 0.1, 0.2]):
                pass
