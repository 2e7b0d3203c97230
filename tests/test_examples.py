"""The examples run as a user runs them: ``python examples/<name>.py``, from any folder."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

OWN_PLANNER = Path(__file__).resolve().parents[1] / "examples" / "own_planner.py"
TIMEOUT_S = 600  # the example takes seconds alone; this only stops a hung run on a busy machine


def test_own_planner_fine_tunes_plans_in_closed_loop_and_reloads(tmp_path: Path) -> None:
    done = subprocess.run(
        [sys.executable, str(OWN_PLANNER)], cwd=tmp_path, capture_output=True, text=True, timeout=TIMEOUT_S, check=False
    )
    assert done.returncode == 0, done.stdout + done.stderr
    lines = done.stdout.splitlines()
    assert len(lines) == 5, done.stdout
    trainable, at_init, loss, closed_loop, saved = lines
    assert re.fullmatch(r"trainable params: [\d,]+ \|\| all params: [\d,]+ \|\| trainable%: [\d.]+", trainable)
    assert at_init == "before fine-tuning: max |wrapped - backbone| 0"
    epochs = re.fullmatch(
        r"fine-tuning: imitation ([\d.]+) -> ([\d.]+), comfort ([\d.]+) -> ([\d.]+) \(epoch 1 -> 10\)", loss
    )
    assert epochs is not None, loss
    assert float(epochs[2]) < float(epochs[1]) and float(epochs[4]) < 0.5 * float(epochs[3]), loss
    assert closed_loop == "closed loop: 20 steps of 3 streams, best plans (3, 8, 2)"
    reloaded = re.fullmatch(
        r"saved \['adapter\.safetensors', 'adapter_config\.json'\] to (.+); reloaded: max difference 0", saved
    )
    assert reloaded is not None, saved
    assert not Path(reloaded[1]).exists(), "the example's temporary folder should be gone"
    assert list(tmp_path.iterdir()) == [], "the example should write nothing into the folder it runs in"
