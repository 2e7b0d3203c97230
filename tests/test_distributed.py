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


def test_two_processes_match_one(tmp_path: Path) -> None:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", str(SCRIPT), str(tmp_path)]
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    script = _load_script()
    assert sorted(p.name for p in (tmp_path / "rank0").iterdir()) == ["epoch-0001", "epoch-0002"]
    assert not (tmp_path / "rank1").exists(), "rank 1 wrote files"
    distributed = load_file(str(tmp_path / "weights.safetensors"))
    single = script.train(None).adapter_state_dict()
    assert set(distributed) == set(single)
    worst = max(float((distributed[k] - single[k]).abs().max()) for k in single)
    # Gradients are summed in another order across processes; Adam keeps the
    # difference at float-rounding size, far below the update itself.
    update = float(single["adapter.out.weight"].abs().max())  # this layer starts at zero
    assert update > 1e-3, "the run did not train"
    assert worst <= 1e-4 and worst <= 0.01 * update, f"largest difference {worst} (update {update})"
