"""`stplug finetune` under torchrun (2 CPU processes, gloo) gives the adapter one process gives; `--device`."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from stplug.recipes import finetune
from stplug.training import distributed

# two short fine-tunings on two logs (62 samples, 2 steps an epoch); no adapter dropout, so that the
# two processes' halves of each batch compute what one process computes for the whole batch
ARGS = [
    "finetune",
    "--set",
    "finetune_types=following_lane_with_lead",
    "--set",
    "finetune_seeds=100-101",
    "--epochs",
    "2",
    "--set",
    "adapter_dropout=0",
]


def _launch(command: list[str], cache: Path) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, STPLUG_CACHE=str(cache), OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    env.pop("WORLD_SIZE", None)
    return subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)


def _succeeded(done: subprocess.CompletedProcess[str]) -> subprocess.CompletedProcess[str]:
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return done


def test_two_processes_fine_tune_as_one(tmp_path: Path, torchrun_attempts) -> None:  # type: ignore[no-untyped-def]
    def two_processes(attempt: int) -> subprocess.CompletedProcess[str]:
        # an empty cache: the main rank writes the logs while the other waits, then reads them
        return _launch(
            [
                sys.executable,
                "-m",
                "torch.distributed.run",
                "--standalone",
                "--nproc_per_node=2",
                "-m",
                "stplug",
                *ARGS,
                "--out",
                str(tmp_path / f"two-{attempt}"),
            ],
            tmp_path / f"cache-{attempt}",
        )

    two = _succeeded(torchrun_attempts(two_processes))
    two_out = Path(two.args[-1])
    cache = tmp_path / f"cache-{two_out.name.removeprefix('two-')}"
    _succeeded(_launch([sys.executable, "-m", "stplug", *ARGS, "--out", str(tmp_path / "one")], cache))

    assert two.stdout.count("62 samples from 2 logs") == 1, two.stdout  # only the main rank reports
    assert two.stderr.count("fine-tuning logs") == 1, two.stderr[-2000:]  # ... and shows the logs' progress
    assert sorted(p.name for p in two_out.iterdir()) == ["adapter", "checkpoints", "training.json"]
    config = json.loads((two_out / "adapter" / "adapter_config.json").read_text())["config"]
    assert config["dropout"] == 0.0  # adapter_dropout is the adapter's STConfig.dropout
    a = load_file(str(two_out / "adapter" / "adapter.safetensors"))
    b = load_file(str(tmp_path / "one" / "adapter" / "adapter.safetensors"))
    assert set(a) == set(b)
    # the attention layers' output biases start at 0 (torch's init): what they hold is what training moved
    update = max(float(t.abs().max()) for k, t in b.items() if k.endswith("out_proj.bias"))
    worst = max(float((a[k] - b[k]).abs().max()) for k in b)
    # gradients summed in another order across the processes: float rounding, far below the update
    assert update > 1e-3, "the fine-tuning did not train"
    assert worst <= 1e-4 and worst <= 0.05 * update, f"largest difference {worst} (update {update})"
    history_two = json.loads((two_out / "training.json").read_text())
    history_one = json.loads((tmp_path / "one" / "training.json").read_text())
    for epoch_two, epoch_one in zip(history_two, history_one, strict=True):  # losses averaged over the ranks
        assert epoch_two["loss"] == pytest.approx(epoch_one["loss"], rel=1e-5)


def test_device_words(monkeypatch: pytest.MonkeyPatch) -> None:
    assert distributed.process_device("cpu") == torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert distributed.process_device("auto") == torch.device("cpu")
    with pytest.raises(ValueError, match="needs GPU 0; torch sees no GPU"):
        distributed.process_device("cuda")
    with pytest.raises(ValueError, match=r"expected one of auto, cpu, cuda or cuda:N"):
        distributed.process_device("tpu")
    for bad in ("cuda:x", "cuda:"):
        with pytest.raises(ValueError, match=r"expected one of"):
            distributed.process_device(bad)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert distributed.process_device("auto") == torch.device("cuda", 0)
    monkeypatch.setenv("LOCAL_RANK", "1")  # under torchrun: this process's GPU
    assert distributed.process_device("cuda") == torch.device("cuda", 1)
    assert distributed.process_device("CUDA:0") == torch.device("cuda", 0)
    with pytest.raises(ValueError, match=r"needs GPU 3; torch sees GPUs 0\.\.1"):
        distributed.process_device("cuda:3")


def test_device_refused_before_any_work(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for word, expected in (("cuda", "torch sees no GPU"), ("gpu", "expected one of")):
        with pytest.raises(SystemExit) as stopped:
            finetune.main(["--device", word, "--out", str(tmp_path / "out")])
        assert stopped.value.code == 2
        err = capsys.readouterr().err
        assert f"--device: device {word!r}" in err and expected in err, err
    assert not (tmp_path / "out").exists()


def test_adapter_dropout_setting() -> None:
    assert finetune.FinetuneSettings().adapter_dropout == 0.1  # STConfig's default, as before the setting
    with pytest.raises(ValueError, match="adapter_dropout=1.0"):
        finetune.FinetuneSettings(adapter_dropout=1.0)


def test_other_commands_refuse_to_run_under_torchrun(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from stplug.recipes import cli

    monkeypatch.setenv("WORLD_SIZE", "2")
    for command in ("demo", "eval", "ablate"):
        with pytest.raises(SystemExit) as stopped:
            cli.main([command, "--quick"])
        assert stopped.value.code == 2
        err = capsys.readouterr().err
        assert f"stplug {command}: error: runs in one process, not under torchrun (WORLD_SIZE=2)" in err, err
