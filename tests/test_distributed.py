"""Fine-tuning under torchrun (2 CPU processes, gloo) matches one process; only rank 0 writes."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

from safetensors.torch import load_file

SCRIPT = Path(__file__).parent / "scripts" / "distributed_finetune.py"


def _load_script():  # type: ignore[no-untyped-def]
    spec = importlib.util.spec_from_file_location("distributed_finetune", SCRIPT)
    module = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
    spec.loader.exec_module(module)  # type: ignore[union-attr]
    return module


def _torchrun(out: Path) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    command = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node=2",
        str(SCRIPT),
        str(out),
    ]
    return subprocess.run(command, env=env, capture_output=True, text=True, timeout=300)


def test_two_processes_match_one(tmp_path: Path, torchrun_attempts) -> None:  # type: ignore[no-untyped-def]
    done = torchrun_attempts(lambda attempt: _torchrun(tmp_path / f"attempt{attempt}"))
    out = Path(done.args[-1])
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    for rank in (0, 1):
        assert f"rank {rank}: finished" in done.stdout, done.stdout[-3000:]
    script = _load_script()
    assert sorted(p.name for p in (out / "rank0").iterdir()) == ["epoch-0001", "epoch-0002"]
    assert not (out / "rank1").exists(), "rank 1 wrote files"
    distributed = load_file(str(out / "weights.safetensors"))
    single = script.train(None).adapter_state_dict()
    assert set(distributed) == set(single)
    worst = max(float((distributed[k] - single[k]).abs().max()) for k in single)
    # Gradients are summed in another order across processes; Adam keeps the
    # difference at float-rounding size, far below the update itself.
    update = float(single["adapter.out.weight"].abs().max())  # this layer starts at zero
    assert update > 1e-3, "the run did not train"
    assert worst <= 1e-4 and worst <= 0.01 * update, f"largest difference {worst} (update {update})"


ABORTED = "Root Cause (first observed failure):\n  rank      : 1 (local_rank: 1)\n  exitcode  : -6 (pid: 18668)\n"


def test_a_native_abort_is_launched_once_more_and_nothing_else_is(torchrun_attempts) -> None:  # type: ignore[no-untyped-def]
    launched: list[int] = []

    def launches(outcomes: list[tuple[int, str]]):  # type: ignore[no-untyped-def]
        """A launch whose attempt k exits with outcomes[k-1] (return code, stderr)."""
        launched.clear()

        def launch(attempt: int) -> subprocess.CompletedProcess[str]:
            launched.append(attempt)
            returncode, stderr = outcomes[attempt - 1]
            return subprocess.CompletedProcess([f"attempt{attempt}"], returncode, "", stderr)

        return launch

    assert torchrun_attempts(launches([(0, "")])).returncode == 0 and launched == [1]
    raised = ABORTED.replace("-6 ", "1 ")  # a Python error in a rank
    assert torchrun_attempts(launches([(1, raised)])).returncode == 1 and launched == [1]
    terminated = ABORTED.replace("-6 ", "-15 ")
    assert torchrun_attempts(launches([(1, terminated)])).returncode == 1 and launched == [1]
    done = torchrun_attempts(launches([(1, ABORTED), (0, "")]))
    assert done.returncode == 0 and done.args == ["attempt2"] and launched == [1, 2]
    done = torchrun_attempts(launches([(1, ABORTED), (1, ABORTED), (0, "")]))
    assert done.returncode == 1 and launched == [1, 2]  # a second abort is the test's failure
