"""A progress display for long runs: a live line on a terminal, sparse lines in a log."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class ProgressLine:
    """Shows ``step/steps``, rate, time left and a few live figures.

    On a terminal the line is redrawn in place at most ``refresh`` times a
    second; otherwise (a log file, CI) one line is written every 10 %.
    """

    def __init__(self, label: str, stream: TextIO | None = None, refresh: float = 4.0) -> None:
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.interactive = self.stream.isatty()
        self.interval = 1.0 / refresh
        self.started = time.perf_counter()
        self.last_draw = 0.0
        self.last_decile = -1

    def __call__(self, step: int, steps: int, figures: dict[str, float | None]) -> None:
        now = time.perf_counter()
        fraction = step / steps if steps else 1.0
        decile = int(fraction * 10)
        done = step >= steps
        if self.interactive:
            if now - self.last_draw < self.interval and not done:
                return
        elif decile == self.last_decile and not done:
            return
        self.last_draw, self.last_decile = now, decile
        elapsed = now - self.started
        rate = step / elapsed if elapsed > 0 else 0.0
        eta = f"{(steps - step) / rate:5.1f}s" if rate > 0 else "   --"
        shown = "  ".join(
            f"{name} {value:.3g}" for name, value in figures.items() if value is not None
        )
        bar = "#" * int(20 * fraction)
        text = (
            f"{self.label} [{bar:<20}] {step}/{steps} {rate:6.0f} steps/s "
            f"eta {eta}  {shown}"
        )
        if self.interactive:
            self.stream.write("\r\x1b[2K" + text + ("\n" if done else ""))
        else:
            self.stream.write(text + "\n")
        self.stream.flush()


class CaseProgress:
    """One line per benchmark case on stderr: which case starts, and the time left.

    A benchmark that runs for minutes then says what it is doing; the figures
    themselves still go to stdout, so ``bench ... > figures.json`` keeps them apart.
    """

    def __init__(self, label: str, cases: int, stream: TextIO | None = None) -> None:
        self.label, self.cases = label, cases
        self.stream = stream if stream is not None else sys.stderr
        self.started = time.perf_counter()
        self.done = 0

    def __call__(self, name: str) -> None:
        """Announce case ``name``; call once per case, just before it runs."""
        elapsed = time.perf_counter() - self.started
        left = ""
        if self.done:
            left = f", about {elapsed / self.done * (self.cases - self.done) / 60:.1f} min left"
        self.done += 1
        self.stream.write(f"{self.label} [{self.done}/{self.cases}] {name}{left}\n")
        self.stream.flush()
