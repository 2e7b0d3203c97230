"""A dependency-free progress bar on stderr (redrawn at most a few times a second)."""

from __future__ import annotations

import sys
import time
from typing import TextIO

_REDRAW_SECONDS = 0.25  # s between redraws on a terminal
_WIDTH = 24  # characters of bar


class Progress:
    """``with Progress(total, "epoch 1/5") as bar: bar.update(loss=0.3)``.

    On a terminal the line is redrawn in place; elsewhere (CI logs) one line is
    printed when the bar closes. ``enabled=False`` prints nothing.
    """

    def __init__(self, total: int, label: str, enabled: bool = True, stream: TextIO | None = None) -> None:
        self.total = max(total, 1)
        self.label = label
        self.enabled = enabled
        self.stream = stream or sys.stderr
        self.count = 0
        self.fields: dict[str, float] = {}
        self.start = time.perf_counter()
        self._last_draw = 0.0
        self._live = enabled and getattr(self.stream, "isatty", lambda: False)()

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _line(self) -> str:
        done = int(_WIDTH * self.count / self.total)
        elapsed = time.perf_counter() - self.start
        rate = self.count / elapsed if elapsed > 0 else 0.0
        eta = f"{(self.total - self.count) / rate:.1f}s" if rate > 0 else "?"  # unknown before the first step
        extra = " ".join(f"{k}={v:.4g}" for k, v in self.fields.items())
        return (
            f"{self.label} [{'#' * done}{'.' * (_WIDTH - done)}] {self.count}/{self.total} "
            f"{elapsed:.1f}s eta {eta} {extra}"
        )

    def update(self, n: int = 1, **fields: float) -> None:
        self.count += n
        self.fields.update(fields)
        now = time.perf_counter()
        if self._live and now - self._last_draw >= _REDRAW_SECONDS:
            self._last_draw = now
            self.stream.write("\r" + self._line())
            self.stream.flush()

    def close(self) -> None:
        if not self.enabled:
            return
        self.stream.write(("\r" if self._live else "") + self._line() + "\n")
        self.stream.flush()
        self.enabled = False
