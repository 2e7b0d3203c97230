"""stplug.finetune: learning, determinism, checkpoints and resume, the schedule."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

import stplug
from stplug.toys import TINY, TOYS, examples
from stplug.training.schedule import warmup_cosine

TOY = TOYS["pluto"]


def fresh(seed: int = 0, **config: object) -> stplug.STModel:
    torch.manual_seed(seed)
    return stplug.attach(TOY.build(TINY), TOY.tap(TINY), stplug.STConfig(**config))  # type: ignore[arg-type]


def data(n: int = 48, past: bool = True) -> list[dict]:
    return examples(TOY, TINY, n, seed=1, past_offset=-10 if past else None)


def adapter_weights(model: stplug.STModel) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in model.adapter_state_dict().items()}


def test_loss_decreases_and_model_is_left_in_eval_mode() -> None:
    model = fresh()
    result = stplug.finetune(model, data(), epochs=5, batch_size=16, lr=3e-3, warmup_epochs=1, progress=False)
    losses = [h["loss"] for h in result.history]
    assert len(losses) == 5 and losses[-1] < 0.8 * losses[0]
    assert {"imitation", "reg", "cls", "comfort", "lr", "grad_norm", "seconds"} <= set(result.history[0])
    assert not model.training


def test_same_seed_same_weights() -> None:
    a, b = fresh(), fresh()
    stplug.finetune(a, data(), epochs=2, batch_size=16, seed=3, progress=False)
    stplug.finetune(b, data(), epochs=2, batch_size=16, seed=3, progress=False)
    wa, wb = adapter_weights(a), adapter_weights(b)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    c = fresh()
    stplug.finetune(c, data(), epochs=2, batch_size=16, seed=4, progress=False)
    assert any(not torch.equal(wa[k], v) for k, v in adapter_weights(c).items())


def test_checkpoint_per_epoch_and_resume_matches_an_uninterrupted_run(tmp_path: Path) -> None:
    straight = fresh()
    stplug.finetune(straight, data(), epochs=4, batch_size=16, checkpoint_dir=tmp_path / "straight", progress=False)
    assert sorted(p.name for p in (tmp_path / "straight").iterdir()) == [f"epoch-000{i}" for i in range(1, 5)]

    calls = {"n": 0}
    loss = stplug.losses.PlanningLoss.for_tap(TOY.tap(TINY))

    def interrupted(output: object, captured: object, batch: dict) -> object:
        calls["n"] += 1
        if calls["n"] > 2 * 3:  # 3 steps per epoch: stop inside epoch 3
            raise KeyboardInterrupt
        return loss(output, captured, batch)

    first = fresh()
    with pytest.raises(KeyboardInterrupt):
        stplug.finetune(
            first, data(), interrupted, epochs=4, batch_size=16, checkpoint_dir=tmp_path / "r", progress=False
        )
    assert sorted(p.name for p in (tmp_path / "r").iterdir()) == ["epoch-0001", "epoch-0002"]
    resumed = fresh()
    result = stplug.finetune(resumed, data(), epochs=4, batch_size=16, checkpoint_dir=tmp_path / "r", progress=False)
    assert [h["epoch"] for h in result.history] == [1, 2, 3, 4]
    ws, wr = adapter_weights(straight), adapter_weights(resumed)
    assert all(torch.allclose(ws[k], wr[k], atol=1e-6) for k in ws)
    # Each checkpoint is an adapter folder in its own right.
    planner = TOY.build(TINY)
    planner.load_state_dict(straight.planner.state_dict())  # the frozen weights it was fine-tuned on
    loaded = stplug.load_adapter(planner, tmp_path / "straight" / "epoch-0004")
    wl = adapter_weights(loaded)
    assert all(torch.equal(ws[k], wl[k]) for k in ws)


def test_resume_with_another_run_length_is_an_error(tmp_path: Path) -> None:
    stplug.finetune(fresh(), data(), epochs=1, batch_size=16, checkpoint_dir=tmp_path, progress=False)
    with pytest.raises(ValueError, match="made for 1 epochs of 3 steps; this run has 2 of 3"):
        stplug.finetune(fresh(), data(), epochs=2, batch_size=16, checkpoint_dir=tmp_path, progress=False)


def _interrupted_after(epochs_done: int, steps_per_epoch: int = 3):  # type: ignore[no-untyped-def]
    loss = stplug.losses.PlanningLoss.for_tap(TOY.tap(TINY))
    calls = {"n": 0}

    def interrupted(output: object, captured: object, batch: dict) -> object:
        calls["n"] += 1
        if calls["n"] > epochs_done * steps_per_epoch:
            raise KeyboardInterrupt
        return loss(output, captured, batch)

    return interrupted


@pytest.mark.parametrize("damage", ["flip weights", "truncate state", "flip state", "drop digest"])
def test_a_damaged_checkpoint_falls_back_to_the_previous_good_epoch(tmp_path: Path, damage: str) -> None:
    straight = fresh()
    stplug.finetune(straight, data(), epochs=4, batch_size=16, progress=False)
    with pytest.raises(KeyboardInterrupt):
        stplug.finetune(
            fresh(), data(), _interrupted_after(3), epochs=4, batch_size=16, checkpoint_dir=tmp_path, progress=False
        )
    newest = tmp_path / "epoch-0003"
    if damage == "flip weights":
        blob = bytearray((newest / "adapter.safetensors").read_bytes())
        blob[-5] ^= 0x01  # one bit inside a tensor
        (newest / "adapter.safetensors").write_bytes(bytes(blob))
    elif damage == "truncate state":
        state = newest / "trainer_state.pt"
        state.write_bytes(state.read_bytes()[:200])
    elif damage == "flip state":
        state = newest / "trainer_state.pt"
        blob = bytearray(state.read_bytes())
        blob[len(blob) // 2] ^= 0x01
        state.write_bytes(bytes(blob))
    else:
        (newest / "trainer_state.sha256").unlink()
    resumed = fresh()
    with pytest.warns(stplug.training.finetuning.CheckpointWarning, match=f"{newest}.*previous epoch"):
        result = stplug.finetune(resumed, data(), epochs=4, batch_size=16, checkpoint_dir=tmp_path, progress=False)
    assert [h["epoch"] for h in result.history] == [1, 2, 3, 4]  # epoch 3 re-run from epoch 2's checkpoint
    ws, wr = adapter_weights(straight), adapter_weights(resumed)
    assert all(torch.allclose(ws[k], wr[k], atol=1e-6) for k in ws)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"lr": 5e-4}, "lr: checkpoint 0.001, now 0.0005"),
        ({"seed": 3}, "seed: checkpoint 0, now 3"),
        ({"clip_norm": 1.0}, "clip_norm: checkpoint 5.0, now 1.0"),
        ({"other_data": True}, "data: checkpoint"),
    ],
)
def test_resuming_another_run_is_refused_unless_forced(tmp_path: Path, change: dict, message: str) -> None:
    with pytest.raises(KeyboardInterrupt):
        stplug.finetune(
            fresh(), data(), _interrupted_after(1), epochs=2, batch_size=16, checkpoint_dir=tmp_path, progress=False
        )
    other = dict(change)
    examples_ = examples(TOY, TINY, 48, seed=2, past_offset=-10) if other.pop("other_data", False) else data()
    with pytest.raises(ValueError, match=f"made by another run.*{message}"):
        stplug.finetune(fresh(), examples_, epochs=2, batch_size=16, checkpoint_dir=tmp_path, progress=False, **other)
    with pytest.warns(stplug.training.finetuning.CheckpointWarning, match="resume='force'"):
        result = stplug.finetune(
            fresh(),
            examples_,
            epochs=2,
            batch_size=16,
            checkpoint_dir=tmp_path,
            progress=False,
            resume="force",
            **other,
        )
    assert [h["epoch"] for h in result.history] == [1, 2]


@pytest.mark.parametrize(
    ("argument", "value", "message"),
    [
        ("clip_norm", -1.0, "clip_norm must be a number > 0"),
        ("clip_norm", 0.0, "clip_norm must be a number > 0"),
        ("epochs", 1.5, "epochs must be an integer >= 1, got 1.5"),
        ("epochs", 0, "epochs must be an integer >= 1"),
        ("batch_size", True, "batch_size must be an integer"),
        ("lr", float("nan"), "lr must be a number > 0"),
        ("lr", -1e-3, "lr must be a number > 0"),
        ("weight_decay", -1.0, "weight_decay must be a number >= 0"),
        ("warmup_epochs", -1, "warmup_epochs must be a number >= 0"),
        ("min_lr", 1.0, "min_lr .* cannot exceed lr"),
        ("seed", -1, "seed must be an integer >= 0"),
        ("resume", "yes", "resume must be True, False or 'force'"),
    ],
)
def test_every_numeric_argument_is_validated_by_name(argument: str, value: object, message: str) -> None:
    with pytest.raises(ValueError, match=f"finetune\\(\\): {message}"):
        stplug.finetune(fresh(), data(8), progress=False, **{argument: value})


def test_nan_in_a_masked_target_step_does_not_reach_the_loss() -> None:
    clean = data(32)
    poisoned = [
        dict(e, target=e["target"].clone(), target_mask=torch.ones(len(e["target"]), dtype=torch.bool)) for e in clean
    ]
    reference = [dict(e, target_mask=p["target_mask"].clone()) for e, p in zip(clean, poisoned)]
    for e, r in zip(poisoned, reference):
        e["target"][-2:] = float("nan")
        e["target_mask"][-2:] = False
        r["target_mask"][-2:] = False
    a, b = fresh(), fresh()
    ra = stplug.finetune(a, poisoned, epochs=1, batch_size=16, progress=False)
    rb = stplug.finetune(b, reference, epochs=1, batch_size=16, progress=False)
    assert ra.history[0]["loss"] == rb.history[0]["loss"]
    wa, wb = adapter_weights(a), adapter_weights(b)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_a_nan_that_reaches_the_loss_names_the_example() -> None:
    examples_ = data(32)
    examples_[21] = dict(examples_[21], target=examples_[21]["target"].clone())
    examples_[21]["target"][3, 0] = float("nan")
    with pytest.raises(FloatingPointError, match="non-finite values in example 21: target"):
        stplug.finetune(fresh(), examples_, epochs=1, batch_size=16, progress=False)


def test_history_by_replay_or_duplicate(monkeypatch: pytest.MonkeyPatch) -> None:
    model = fresh()
    used = {"replay": 0}
    original = stplug.STModel.replay

    def counting(self: stplug.STModel, *args: object, **kwargs: object) -> object:
        used["replay"] += 1
        return original(self, *args, **kwargs)

    monkeypatch.setattr(stplug.STModel, "replay", counting)
    stplug.finetune(model, data(32), epochs=1, batch_size=16, progress=False)
    assert used["replay"] == 2
    duplicate = fresh(history="duplicate")
    result = stplug.finetune(duplicate, data(32, past=False), epochs=1, batch_size=16, progress=False)
    assert used["replay"] == 2 and result.history


def test_bad_calls_are_errors() -> None:
    model = fresh()
    with pytest.raises(ValueError, match="non-empty sequence"):
        stplug.finetune(model, [], progress=False)
    for p in model.trainable_parameters():
        p.requires_grad_(False)
    with pytest.raises(RuntimeError, match="no trainable parameters"):
        stplug.finetune(model, data(8), progress=False)
    with pytest.raises(TypeError, match="returned by stplug.attach"):
        stplug.finetune(TOY.build(TINY), data(8), progress=False)  # type: ignore[arg-type]


def test_progress_bar_prints_one_line_per_epoch(capsys: pytest.CaptureFixture[str]) -> None:
    stplug.finetune(fresh(), data(16), epochs=2, batch_size=8, progress=True)
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("epoch")]
    assert len(lines) == 2 and lines[0].startswith("epoch 1/2 [") and "loss=" in lines[0]


def test_warmup_then_cosine() -> None:
    param = torch.nn.Parameter(torch.zeros(1))
    optimiser = torch.optim.AdamW([param], lr=1e-3)
    schedule = warmup_cosine(optimiser, total_steps=10, warmup_steps=3, min_lr=1e-6)
    rates = []
    for _ in range(10):
        rates.append(optimiser.param_groups[0]["lr"])
        optimiser.step()
        schedule.step()
    assert rates[:4] == pytest.approx([2.5e-4, 5e-4, 7.5e-4, 1e-3])
    assert all(a >= b for a, b in zip(rates[3:], rates[4:]))
    assert optimiser.param_groups[0]["lr"] == pytest.approx(1e-6)


def _recipe_run(tmp_path: Path, out: Path, epochs: int = 2, resume: bool = True):  # noqa: ANN202
    from stplug.recipes.finetune import FinetuneSettings, finetune_adapter

    settings = FinetuneSettings(epochs=epochs, finetune_seeds="100")
    return finetune_adapter(settings, out, ["following_lane_with_lead"], duration=1.0, progress=False, resume=resume)


def test_a_rerun_of_a_killed_finetune_clears_its_leftovers_and_resumes_to_the_same_adapter(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """stplug finetune killed after its first epoch checkpoint, with a killed save's temporaries under --out:
    the rerun removes those of dead processes (not a running one's), resumes at epoch 2 and ends with the
    adapter, bit for bit, of a run never stopped. An unfinished run of other settings is refused before work."""
    import os

    from stplug.recipes import finetune as recipe
    from stplug.training import finetuning

    monkeypatch.setenv("STPLUG_CACHE", str(tmp_path / "cache"))
    straight = _recipe_run(tmp_path, tmp_path / "straight")
    saving = finetuning._save_checkpoint

    def killed_after_epoch_1(model: stplug.STModel, folder: Path, state: dict) -> Path:
        path = saving(model, folder, state)
        if state["epoch"] == 1:
            raise KeyboardInterrupt  # stands for kill -9 once the checkpoint is on disk
        return path

    out = tmp_path / "out"
    monkeypatch.setattr(finetuning, "_save_checkpoint", killed_after_epoch_1)
    with pytest.raises(KeyboardInterrupt):
        _recipe_run(tmp_path, out)
    monkeypatch.setattr(finetuning, "_save_checkpoint", saving)
    dead, live = 999_999_999, os.getppid()  # no process has the first pid; the second one runs
    (out / f".adapter.tmp-{dead}-deadbeef").mkdir()
    (out / f".training.json.tmp-{dead}-deadbeef").write_text("[")
    (out / f".training.json.tmp-{live}-cafecafe").write_text("[")
    (out / "checkpoints" / f".epoch-0002.tmp-{dead}-deadbeef").mkdir()
    with pytest.raises(recipe.ResumeRefused, match=r"unfinished run made otherwise \(epochs: 2 there, 3 now"):
        _recipe_run(tmp_path, out, epochs=3)
    trained_epochs = []
    monkeypatch.setattr(
        finetuning, "_save_checkpoint", lambda m, f, s: trained_epochs.append(s["epoch"]) or saving(m, f, s)
    )
    resumed = _recipe_run(tmp_path, out)
    assert trained_epochs == [2]  # epoch 1 came from its checkpoint
    ws, wr = straight.model.adapter_state_dict(), resumed.model.adapter_state_dict()
    assert ws.keys() == wr.keys() and all(torch.equal(ws[k], wr[k]) for k in ws)
    assert [h["loss"] for h in resumed.result.history] == [h["loss"] for h in straight.result.history]
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["adapter", "checkpoints", "training.json", f".training.json.tmp-{live}-cafecafe"]
    )
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["epoch-0001", "epoch-0002", "run.json"]
    # a finished run of other settings is replaced (a fresh start), not refused
    assert recipe.prepare_checkpoints(out, {"other": "run"}, resume=True, report=False) is False
