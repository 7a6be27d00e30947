"""Progress of long work (``train``, ``evaluate``, ``domain``) on standard error.

The stages report plain lines such as ``"evaluate 12/60 scans"``. On a terminal each line that
counts ``k/n`` redraws one status line in place with a bar and the time left (measured from the
first line of that count); elsewhere (a log file, CI) every line is printed as it is, so logs
stay one line a step and grep-able.
"""

from __future__ import annotations

import re
import sys
import time
from typing import TextIO

__all__ = ["ProgressPrinter", "stderr_progress"]

_COUNT = re.compile(r"(\d+)/(\d+)")
_BAR = 24


class ProgressPrinter:
    """A ``progress(line)`` callback that draws a bar on a terminal, lines elsewhere."""

    def __init__(self, stream: TextIO | None = None, interactive: bool | None = None) -> None:
        self.stream = stream
        self.interactive = interactive
        self._started: dict[str, tuple[float, int]] = {}
        self._open = False

    def _out(self) -> TextIO:
        return self.stream if self.stream is not None else sys.stderr

    def __call__(self, line: str) -> None:
        out = self._out()
        interactive = self.interactive if self.interactive is not None else out.isatty()
        match = _COUNT.search(line)
        if not interactive or match is None:
            if self._open:
                out.write("\n")
                self._open = False
            print(line, file=out, flush=True)
            return
        done, total = int(match.group(1)), max(int(match.group(2)), 1)
        key = line[: match.start()]
        now = time.monotonic()
        t0, first = self._started.setdefault(key, (now, done))
        rate = (now - t0) / (done - first) if done > first else float("nan")
        left = rate * (total - done)
        eta = f"  {left // 60:.0f} min {left % 60:02.0f} s left" if left == left else ""
        filled = round(_BAR * min(done, total) / total)
        out.write(f"\r{line[: match.end()]} [{'#' * filled}{'.' * (_BAR - filled)}] "
                  f"{100 * done / total:3.0f} %{eta}\x1b[K")  # fmt: skip
        self._open = done < total
        if not self._open:
            out.write("\n")
            self._started.pop(key, None)
        out.flush()


#: The callback the command-line tools hand to long stages.
stderr_progress = ProgressPrinter()
