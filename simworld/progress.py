"""A progress display for long runs: a live line on a terminal, sparse lines in a log."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class LiveLine:
    """One status line: on a terminal redrawn in place at most ``refresh`` times a
    second, otherwise (a log file, CI) written once every 10 % (and at the end).

    The sim's, the demo's and the sweep's progress all draw through it.
    """

    def __init__(self, stream: TextIO | None = None, refresh: float = 4.0) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.interactive = self.stream.isatty()
        self.interval = 1.0 / refresh
        self.started = time.perf_counter()
        self.last_draw = 0.0
        self.last_decile = -1

    def due(self, fraction: float, finished: bool) -> bool:
        """Whether a line is due now at ``fraction`` done (and note that it is drawn)."""
        now, decile = time.perf_counter(), int(fraction * 10)
        if self.interactive:
            if now - self.last_draw < self.interval and not finished:
                return False
        elif decile == self.last_decile and not finished:
            return False
        self.last_draw, self.last_decile = now, decile
        return True

    def elapsed(self) -> float:
        return time.perf_counter() - self.started

    def show(self, text: str, finished: bool) -> None:
        if self.interactive:
            self.stream.write("\r\x1b[2K" + text + ("\n" if finished else ""))
        else:
            self.stream.write(text + "\n")
        self.stream.flush()


def bar(fraction: float) -> str:
    """``[####      ]``: 20 characters of progress."""
    return f"[{'#' * int(20 * fraction):<20}]"


class ProgressLine:
    """Shows ``step/steps``, rate, time left and a few live figures (:class:`LiveLine`)."""

    def __init__(self, label: str, stream: TextIO | None = None, refresh: float = 4.0) -> None:
        self.label = label
        self.line = LiveLine(stream, refresh)

    def __call__(self, step: int, steps: int, figures: dict[str, float | None]) -> None:
        fraction = step / steps if steps else 1.0
        done = step >= steps
        if not self.line.due(fraction, done):
            return
        elapsed = self.line.elapsed()
        rate = step / elapsed if elapsed > 0 else 0.0
        eta = f"{(steps - step) / rate:5.1f}s" if rate > 0 else "   --"
        shown = "  ".join(
            f"{name} {value:.3g}" for name, value in figures.items() if value is not None
        )
        text = (
            f"{self.label} {bar(fraction)} {step}/{steps} {rate:6.0f} steps/s "
            f"eta {eta}  {shown}"
        )
        self.line.show(text, done)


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
