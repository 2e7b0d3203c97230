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
        stplug.finetune(first, data(), interrupted, epochs=4, batch_size=16, checkpoint_dir=tmp_path / "r", progress=False)
    assert sorted(p.name for p in (tmp_path / "r").iterdir()) == ["epoch-0001", "epoch-0002"]
    resumed = fresh()
    result = stplug.finetune(resumed, data(), epochs=4, batch_size=16, checkpoint_dir=tmp_path / "r", progress=False)
    assert [h["epoch"] for h in result.history] == [1, 2, 3, 4]
    ws, wr = adapter_weights(straight), adapter_weights(resumed)
    assert all(torch.allclose(ws[k], wr[k], atol=1e-6) for k in ws)
    # Each checkpoint is an adapter folder in its own right.
    loaded = stplug.load_adapter(TOY.build(TINY), tmp_path / "straight" / "epoch-0004")
    wl = adapter_weights(loaded)
    assert all(torch.equal(ws[k], wl[k]) for k in ws)


def test_resume_with_another_run_length_is_an_error(tmp_path: Path) -> None:
    stplug.finetune(fresh(), data(), epochs=1, batch_size=16, checkpoint_dir=tmp_path, progress=False)
    with pytest.raises(ValueError, match="made for 1 epochs of 3 steps; this run has 2 of 3"):
        stplug.finetune(fresh(), data(), epochs=2, batch_size=16, checkpoint_dir=tmp_path, progress=False)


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
