"""Progress of a long run on stderr: one line updated in place on a terminal, plain lines in a pipe."""

from __future__ import annotations

import sys
import time
from typing import TextIO

PLAIN_EVERY_S = 1.0  # a plain line this often when stderr is not a terminal
TTY_EVERY_S = 0.2  # the terminal's line is redrawn this often
_CLEAR = "\x1b[K"  # erase to the end of the line


class Progress:
    """Simulated time, share done and speed of a run. On a terminal the line is redrawn in place
    (the cursor left at its start, so a message printed meanwhile overwrites it) and erased by
    `close`; elsewhere (a pipe, a log file) it is a new line a second."""

    def __init__(self, total_steps: int, dt: float, enabled: bool = True, label: str = "",
                 stream: TextIO | None = None):
        self.total, self.dt, self.enabled, self.label = total_steps, dt, enabled, label
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.every = TTY_EVERY_S if self.tty else PLAIN_EVERY_S
        self.start = self.last = time.perf_counter()
        self.shown = False

    def line(self, step: int, now: float) -> str:
        rate = step / max(now - self.start, 1e-9)
        return (f"{self.label}t = {step * self.dt:7.2f} / {self.total * self.dt:.2f} s "
                f"({100 * step / max(self.total, 1):5.1f} %)  {rate:8.0f} steps/s  {rate * self.dt:6.1f}x real time")

    def update(self, step: int) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if now - self.last >= self.every:
            self.last = now
            self.show(self.line(step, now))

    def show(self, text: str) -> None:
        """Any status text, in the progress line's place."""
        if not self.enabled:
            return
        if self.tty:
            self.stream.write(f"{text}{_CLEAR}\r")
            self.shown = True
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def close(self) -> None:
        """Erase the terminal's line (nothing to do in a pipe)."""
        if self.tty and self.shown:
            self.stream.write(_CLEAR)
            self.stream.flush()
            self.shown = False

    def elapsed(self) -> float:
        return time.perf_counter() - self.start
