"""Signs of life for long work, on stderr (so a parsed stdout, `--json -`, stays clean): a rich bar
with the rate and an ETA on a terminal, and off a terminal (CI logs, pipes) one plain line every
few seconds, `tether: WHAT: DONE/TOTAL UNIT (P%), RATE UNIT/s, eta H:MM:SS`."""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Callable

INTERVAL_ENV = "TETHER_PROGRESS_INTERVAL"  # seconds between plain lines off a terminal
INTERVAL = 10.0

_live: list = []  # the rich Progress a terminal shows now; nested work adds its task to it


def interval() -> float:
    """Seconds between plain lines: $TETHER_PROGRESS_INTERVAL, else 10 (a bad value is ignored:
    a sign of life is never worth an error)."""
    raw = os.environ.get(INTERVAL_ENV)
    try:
        value = float(raw) if raw is not None else INTERVAL
    except ValueError:
        return INTERVAL
    return value if math.isfinite(value) and value >= 0 else INTERVAL


def clock(seconds: float) -> str:
    """H:MM:SS, as rich's columns show elapsed and remaining time."""
    if not math.isfinite(seconds):
        return "-:--:--"
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


class Progress:
    """`with Progress("train iql ×3 seeds", total, unit="steps") as advance: ... advance(n)`.

    `done` is work finished before (a resumed run): counted in the bar, not in the rate. Off a
    terminal the first line comes after `every` seconds (default: interval()), so work shorter
    than that prints nothing; a closing line follows when any line was printed. `enabled=False`
    is silent."""

    def __init__(self, what: str, total: int | None, *, unit: str = "steps", done: int = 0,
                 enabled: bool = True, every: float | None = None):
        self.what, self.total, self.unit, self.done = what, total, unit, int(done)
        self.enabled, self.every = enabled, every

    def __enter__(self) -> Callable[[int], None]:
        self.mode = None
        if not self.enabled:
            return lambda n=1: None
        self.stream = sys.stderr
        self.t0 = self.last = time.perf_counter()
        self.count, self.lines = 0, 0
        self.mode = "bar" if _isatty(self.stream) else "lines"
        if self.mode == "bar":
            self._start_bar()
        else:
            self.period = interval() if self.every is None else self.every
        return self.advance

    def advance(self, n: int = 1) -> None:
        self.count += int(n)
        now = time.perf_counter()
        if self.mode == "bar":
            self.bar.update(self.task, advance=int(n), rate=f"{self._rate(now):,.0f} {self.unit}/s")
        elif now - self.last >= self.period:
            self.last = now
            self._line(now)

    def _rate(self, now: float) -> float:
        return self.count / max(now - self.t0, 1e-9)

    def _line(self, now: float) -> None:
        rate, at = self._rate(now), self.done + self.count
        if self.total:
            left = (self.total - at) / rate if rate > 0 else math.inf
            where = f"{at:,}/{self.total:,} {self.unit} ({100 * at / self.total:.0f}%)"
            tail = f", eta {clock(left)}"
        else:
            where, tail = f"{at:,} {self.unit}", ""
        self.lines += 1
        print(f"tether: {self.what}: {where}, {rate:,.0f} {self.unit}/s{tail}", file=self.stream, flush=True)

    def _start_bar(self) -> None:
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.owner = not _live
        if self.owner:
            bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                           TextColumn("{task.fields[rate]}"), TimeElapsedColumn(), TextColumn("eta"),
                           TimeRemainingColumn(), console=Console(file=self.stream), transient=False)
            bar.start()
            _live.append(bar)
        self.bar = _live[0]
        self.task = self.bar.add_task(self.what, total=self.total, completed=self.done, rate="…")

    def __exit__(self, *exc) -> bool:
        if self.mode == "bar":
            if self.owner:
                _live.pop().stop()
            else:
                self.bar.remove_task(self.task)  # the outer bar stays, without the finished inner one
        elif self.mode == "lines" and self.lines and exc[0] is None:
            now = time.perf_counter()
            print(f"tether: {self.what}: done, {self.done + self.count:,} {self.unit} in "
                  f"{clock(now - self.t0)} ({self._rate(now):,.0f} {self.unit}/s)",
                  file=self.stream, flush=True)
        return False


def _isatty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False
