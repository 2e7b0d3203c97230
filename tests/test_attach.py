"""attach(): identity at init, freezing, disabled(), hooks and errors, over the toy matrix."""

from __future__ import annotations

import dataclasses

import pytest
import torch

import stplug
from stplug.testing import max_abs_diff, randomise_adapter
from stplug.toys import TINY, TOYS, Toy


def make(toy: Toy, config: stplug.STConfig | None = None, seed: int = 0) -> tuple[torch.nn.Module, stplug.STModel]:
    torch.manual_seed(seed)
    planner = toy.build(TINY).eval()
    return planner, stplug.attach(planner, toy.tap(TINY), config or stplug.STConfig())


def test_identity_at_init(toy: Toy, fusion: str) -> None:
    planner, model = make(toy, stplug.STConfig(fusion=fusion))
    model.eval()
    batch = toy.inputs(TINY, 4, seed=1)
    with torch.no_grad():
        assert max_abs_diff(model(batch), planner(batch)) <= 1e-5
        with model.streams(range(4)):
            for _ in range(12):  # also with a full history in the pool
                out = model(batch)
        assert max_abs_diff(out, planner(batch)) <= 1e-5


def test_output_structure_is_the_planner_s(toy: Toy) -> None:
    planner, model = make(toy)
    batch = toy.inputs(TINY, 2, seed=1)
    out, ref = model(batch), planner(batch)
    assert type(out) is type(ref)
    if isinstance(ref, dict):
        assert list(out) == list(ref)


def test_only_adapter_trains_and_outputs_change(toy: Toy, fusion: str) -> None:
    planner, model = make(toy, stplug.STConfig(fusion=fusion, dropout=0.0))
    frozen = {n: p.detach().clone() for n, p in planner.named_parameters()}
    assert all(not p.requires_grad for p in planner.parameters())
    trainable = {id(p) for p in model.trainable_parameters()}
    assert trainable == {id(p) for p in model.adapter.parameters()}
    batch = toy.inputs(TINY, 4, seed=2)
    target = toy.target(TINY, batch)
    loss_fn = stplug.losses.PlanningLoss.for_tap(model.tap, comfort_weight=0.0)
    optimiser = torch.optim.AdamW(model.trainable_parameters(), lr=1e-2)
    model.train()
    for _ in range(3):
        model(batch)
        loss, _ = loss_fn(None, model.captured, {"target": target})
        loss.backward()
        optimiser.step()
        optimiser.zero_grad()
    for name, p in planner.named_parameters():
        assert torch.equal(p, frozen[name]), f"backbone parameter {name} changed"
    model.eval()
    with torch.no_grad():
        assert max_abs_diff(model(batch), planner(batch)) > 1e-4


def test_train_modules_are_copies_and_train(toy: Toy) -> None:
    head = {
        "pluto": "trajectory_head",
        "upstream_pluto": "planning_decoder.trajectory_head",
        "plantf": "trajectory_head",
        "single": "head",
    }[toy.name]
    planner, model = make(toy, stplug.STConfig(train_modules=(head,)))
    original = dict(planner.named_modules())[head]
    assert all(p.requires_grad for p in model.trained.parameters())
    randomise_adapter(model)
    batch = toy.inputs(TINY, 2, seed=3)
    with torch.no_grad():
        adapted = model(batch)
        # The planner itself still holds its own head, untouched.
        assert dict(planner.named_modules())[head] is original
        with model.disabled():
            assert max_abs_diff(model(batch), planner(batch)) == 0.0
    assert max_abs_diff(adapted, planner(batch)) > 1e-4


def test_disabled_is_exactly_the_backbone_and_restores(toy: Toy) -> None:
    planner, model = make(toy)
    randomise_adapter(model)
    model.eval()
    batch = toy.inputs(TINY, 3, seed=4)
    with torch.no_grad():
        adapted = model(batch)
        with model.disabled():
            base = model(batch)
        assert max_abs_diff(base, planner(batch)) == 0.0
        assert max_abs_diff(adapted, base) > 1e-4
        assert max_abs_diff(model(batch), adapted) <= 1e-6


def test_trainable_parameter_summary(capsys: pytest.CaptureFixture[str]) -> None:
    _, model = make(TOYS["pluto"])
    line = model.print_trainable_parameters()
    assert capsys.readouterr().out.strip() == line
    n_adapter = sum(p.numel() for p in model.adapter.parameters())
    n_all = n_adapter + sum(p.numel() for p in model.planner.parameters())
    assert (
        line == f"trainable params: {n_adapter:,} || all params: {n_all:,} || trainable%: {100 * n_adapter / n_all:.4f}"
    )


def test_unload_restores_requires_grad() -> None:
    planner = TOYS["pluto"].build(TINY)
    planner.score_head.requires_grad_(False)
    flags = {n: p.requires_grad for n, p in planner.named_parameters()}
    model = stplug.attach(planner, TOYS["pluto"].tap(TINY))
    assert not any(p.requires_grad for p in planner.parameters())
    assert model.unload() is planner
    assert {n: p.requires_grad for n, p in planner.named_parameters()} == flags


def test_hooks_are_removed_also_when_the_planner_raises(toy: Toy) -> None:
    planner, model = make(toy)
    with pytest.raises(Exception):
        model("not a batch")
    for module in planner.modules():
        assert not module._forward_hooks and not module._forward_pre_hooks
    batch = toy.inputs(TINY, 2, seed=5)
    with torch.no_grad():
        assert max_abs_diff(model(batch), planner(batch)) <= 1e-5


def test_planner_raising_after_planning_site_leaves_pool_untouched() -> None:
    planner, model = make(TOYS["pluto"])
    randomise_adapter(model)  # so that any history left in the pool would change the next output
    batch = TOYS["pluto"].inputs(TINY, 2, seed=6)
    snapshot = {k: v.clone() for k, v in batch.items()}

    def boom(*_: object) -> None:
        raise RuntimeError("head failed")

    handle = planner.score_head.register_forward_hook(boom)
    with pytest.raises(RuntimeError, match="head failed"), model.streams(["a", "b"]):
        model(batch)
    handle.remove()
    assert len(model.pool) == 0  # the failed call stored nothing
    assert all(torch.equal(batch[k], v) for k, v in snapshot.items())  # and changed none of the planner's inputs
    with model.streams(["a", "b"]):  # the next call runs as the first call of these streams
        again = model(batch)
    _, fresh = make(TOYS["pluto"])
    fresh.load_adapter_state_dict(model.adapter_state_dict())
    with fresh.streams(["a", "b"]):
        first = fresh(batch)
    assert max_abs_diff(again, first) == 0.0 and len(model.pool) == len(fresh.pool) > 0


def test_wrong_module_path_lists_nearest_names() -> None:
    planner = TOYS["pluto"].build(TINY)
    tap = stplug.Tap(planning=("decodr", "b r m d"))
    with pytest.raises(stplug.TapError, match=r"'decodr' does not exist.*nearest: 'decoder'"):
        stplug.attach(planner, tap)


def test_layout_that_does_not_fit_names_site_axes_and_shape() -> None:
    planner = TOYS["pluto"].build(TINY)
    model = stplug.attach(planner, stplug.Tap(planning=("decoder", "b k d")), stplug.STConfig(d_model=TINY.d))
    with pytest.raises(stplug.TapError, match=r"planning='decoder'.*'b k d'.*\(2, 3, 4, 16\)"):
        model(TOYS["pluto"].inputs(TINY, 2, seed=0))


def test_inconsistent_axis_sizes_between_sites() -> None:
    planner = TOYS["pluto"].build(TINY)
    with pytest.raises(stplug.TapError, match="scene_mask layout 'b m' must be the scene's axes"):
        TOYS["pluto"].tap(TINY).replace(scene_mask=("encoder@mask", "b m"))
    bad = TOYS["pluto"].tap(TINY).replace(query_mask=("encoder@mask", "b r"))  # (b, 12) is no mask over r
    model = stplug.attach(planner, bad)
    with pytest.raises(
        stplug.TapError, match=r"queries='decoder@query'.*axis 'r' of size 3.*query_mask='encoder@mask'.*gave 12"
    ):
        model(TOYS["pluto"].inputs(TINY, 2, seed=0))


def test_nan_in_a_captured_tensor_is_an_error() -> None:
    planner, model = make(TOYS["pluto"])
    batch = TOYS["pluto"].inputs(TINY, 2, seed=0)
    batch["ego"][0, 2] = float("nan")
    with pytest.raises(FloatingPointError, match=r"site (scene|queries|planning)=.*NaN or inf"):
        model(batch)


def test_stream_ids_must_match_the_batch() -> None:
    _, model = make(TOYS["pluto"])
    batch = TOYS["pluto"].inputs(TINY, 3, seed=0)
    with pytest.raises(ValueError, match="2 ids but the batch has 3 rows"), model.streams([1, 2]):
        model(batch)
    with pytest.raises(ValueError, match="distinct"), model.streams([1, 1, 2]):
        pass


def test_site_never_reached_is_an_error() -> None:
    planner = TOYS["single"].build(TINY)
    planner.unused = torch.nn.Linear(TINY.d, TINY.d)
    tap = TOYS["single"].tap(TINY).replace(trajectory=("unused", "b t c"))
    model = stplug.attach(planner, tap)
    with pytest.raises(stplug.TapError, match="never reached"):
        model(TOYS["single"].inputs(TINY, 2, seed=0))


def test_scene_after_planning_is_an_error() -> None:
    planner = TOYS["pluto"].build(TINY)
    tap = TOYS["pluto"].tap(TINY).replace(scene=("score_head", "b r d"), scene_mask=None)
    model = stplug.attach(planner, tap, stplug.STConfig(scene_dim=1))
    with pytest.raises(stplug.TapError, match="had not been reached when the planning site"):
        model(TOYS["pluto"].inputs(TINY, 2, seed=0))


def test_attach_without_tap_needs_a_registered_class() -> None:
    planner = TOYS["pluto"].build(TINY)
    with pytest.raises(stplug.TapError, match="no tap is registered for PlutoShaped"):
        stplug.attach(planner)

    class Registered(type(planner)):  # type: ignore[misc]
        pass

    stplug.register_tap(Registered, TOYS["pluto"].tap(TINY))
    model = stplug.attach(Registered(TINY))
    assert model.tap == TOYS["pluto"].tap(TINY)


def test_example_batch_gives_exact_sizes() -> None:
    planner = TOYS["upstream_pluto"].build(TINY)
    batch = TOYS["upstream_pluto"].inputs(TINY, 2, seed=0)
    model = stplug.attach(planner, TOYS["upstream_pluto"].tap(TINY), example=batch)
    assert (model.d_model, model.scene_dim) == (TINY.d, TINY.d)
    with pytest.raises(stplug.TapError, match="d_model=8 but the example batch gives 16"):
        stplug.attach(planner, TOYS["upstream_pluto"].tap(TINY), stplug.STConfig(d_model=8, heads=2), example=batch)


def test_best_trajectory_picks_the_top_valid_score() -> None:
    planner, model = make(TOYS["upstream_pluto"])
    batch = TOYS["upstream_pluto"].inputs(TINY, 4, seed=7)
    model(batch)
    captured = model.captured
    best = captured.best()
    score = captured.score.masked_fill(captured.mode_padding, float("-inf"))
    for i in range(4):
        assert torch.equal(best[i], captured.trajectory[i, score[i].argmax()])
        assert not captured.mode_padding[i, score[i].argmax()]


def test_attaching_twice_to_one_planner_is_an_error_until_unloaded() -> None:
    import copy

    planner, model = make(TOYS["pluto"])
    with pytest.raises(RuntimeError, match="already has an adapter attached"):
        stplug.attach(planner, TOYS["pluto"].tap(TINY))
    stplug.attach(copy.deepcopy(planner), TOYS["pluto"].tap(TINY))  # a copy is another planner
    model.unload()
    again = stplug.attach(planner, TOYS["pluto"].tap(TINY))
    assert again.planner is planner
    with pytest.raises(RuntimeError, match="unloaded"):
        model(TOYS["pluto"].inputs(TINY, 1, seed=0))


def test_unload_after_a_failed_load_restores_requires_grad(tmp_path) -> None:  # type: ignore[no-untyped-def]
    planner, model = make(TOYS["pluto"])
    path = model.save_adapter(tmp_path / "a")
    model.unload()
    wider = dataclasses.replace(TINY, d=2 * TINY.d)
    other = TOYS["pluto"].build(wider)
    flags = {n: p.requires_grad for n, p in other.named_parameters()}
    with pytest.raises(stplug.AdapterFileError):
        stplug.load_adapter(other, path)
    assert {n: p.requires_grad for n, p in other.named_parameters()} == flags
    stplug.attach(other, TOYS["pluto"].tap(wider))  # the failed load left no adapter behind


class _MeanPlanner(torch.nn.Module):
    """A planner that accepts an empty batch: scene (b, n, 4) -> 3 candidate plans (b, 3, 5, 2) and scores."""

    def __init__(self, d: int = 8) -> None:
        super().__init__()
        self.encoder = torch.nn.Linear(4, d)
        self.queries = torch.nn.Parameter(torch.randn(3, d))
        self.decoder = torch.nn.Linear(d, d)
        self.trajectory_head = torch.nn.Linear(d, 10)
        self.score_head = torch.nn.Linear(d, 1)

    def forward(self, scene: torch.Tensor) -> dict[str, torch.Tensor]:
        tokens = self.encoder(scene)  # (b, n, d)
        q = self.decoder(self.queries[None] + tokens.mean(dim=1, keepdim=True))  # (b, 3, d)
        return {"trajectory": self.trajectory_head(q).unflatten(-1, (5, 2)), "score": self.score_head(q)[..., 0]}


@pytest.mark.parametrize("use_streams", [False, True])
def test_an_empty_batch_gives_an_empty_result(use_streams: bool) -> None:
    torch.manual_seed(0)
    planner = _MeanPlanner().eval()
    tap = stplug.Tap(
        planning=("decoder", "b m d"),
        scene=("encoder", "b n d"),
        trajectory=("[trajectory]", "b m t c"),
        score=("[score]", "b m"),
        trajectory_channels="x y",
    )
    model = stplug.attach(planner, tap, stplug.STConfig(interval=5, heads=2))
    randomise_adapter(model)
    empty = torch.zeros(0, 6, 4)
    with torch.no_grad():
        if use_streams:
            with model.streams([]):
                out = model(empty)
        else:
            out = model(empty)
        with model.streams(["a"]):  # a non-empty batch still works after it
            model(torch.randn(1, 6, 4))
    assert out["trajectory"].shape == (0, 3, 5, 2) and out["score"].shape == (0, 3)
    assert model.pool.stream_ids == ["a"]


def test_the_wrapped_model_loads_the_planners_own_checkpoint_and_its_own_state() -> None:
    """nuPlan's planner wrappers call ``load_state_dict(checkpoint)`` on the model they are given: a planner
    checkpoint loads into the frozen planner (the adapter untouched); the wrapper's own state dict loads as torch's."""
    from stplug.toys import TINY, TOYS

    toy = TOYS["pluto"]
    torch.manual_seed(0)
    model = stplug.attach(toy.build(TINY), toy.tap(TINY))
    trained = toy.build(TINY)  # other planner weights of the same shapes
    adapter_before = {k: v.clone() for k, v in model.adapter_state_dict().items()}
    report = model.load_state_dict(trained.state_dict())
    assert not report.missing_keys and not report.unexpected_keys
    assert all(torch.equal(v, trained.state_dict()[k]) for k, v in model.planner.state_dict().items())
    assert all(torch.equal(v, adapter_before[k]) for k, v in model.adapter_state_dict().items())
    assert not any(p.requires_grad for p in model.planner.parameters())  # still frozen
    whole = {k: v.clone() for k, v in model.state_dict().items()}
    with torch.no_grad():
        for p in model.adapter.parameters():
            p.add_(1.0)
    model.load_state_dict(whole)  # the wrapper's own keys: torch's behaviour
    assert all(torch.equal(v, adapter_before[k]) for k, v in model.adapter_state_dict().items())
    with pytest.raises(RuntimeError, match="Missing key"):
        model.load_state_dict({"no_such.weight": torch.zeros(1)})


@pytest.mark.parametrize("dtype", [torch.float64, torch.bfloat16])
def test_the_adapter_takes_the_planners_dtype(dtype: torch.dtype) -> None:
    """attach(planner.double()) or .bfloat16(): the adapter is built in that dtype, so calls and fine-tuning work
    and the identity at init holds."""
    from stplug.toys import TINY, TOYS, examples

    toy = TOYS["pluto"]
    torch.manual_seed(0)
    planner = toy.build(TINY).to(dtype).eval()
    model = stplug.attach(planner, toy.tap(TINY))
    assert {p.dtype for p in model.adapter.parameters()} == {dtype}
    import torch.utils._pytree as pytree

    data = [
        pytree.tree_map(lambda v: v.to(dtype) if isinstance(v, torch.Tensor) and v.is_floating_point() else v, e)
        for e in examples(toy, TINY, 8, seed=1)
    ]
    batch = torch.utils.data.default_collate(data)["inputs"]
    with torch.no_grad():
        assert max_abs_diff(model(batch), planner(batch)) == 0.0
    stplug.finetune(model, data, epochs=1, batch_size=4, progress=False)
