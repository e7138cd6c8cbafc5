"""The one progress convention of every long command (`fleet run`, the plant, `fleet sweep`): on
stderr, one line updated in place on a terminal, a plain line a second in a pipe or a log file.

`StatusLine` is the convention; `Progress` is a run's line (simulated time, share done, speed)."""

from __future__ import annotations

import sys
import time
from typing import TextIO

PLAIN_EVERY_S = 1.0  # a plain line this often when stderr is not a terminal
TTY_EVERY_S = 0.2  # the terminal's line is redrawn this often
_CLEAR = "\x1b[K"  # erase to the end of the line


class StatusLine:
    """One status line on `stream` (stderr by default). On a terminal it is redrawn in place (the
    cursor left at its start, so a message printed meanwhile overwrites it) and erased by `close`;
    elsewhere (a pipe, a log file) each `show` is a new line, and `due` allows one a second."""

    def __init__(self, enabled: bool = True, stream: TextIO | None = None):
        self.enabled = enabled
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.every = TTY_EVERY_S if self.tty else PLAIN_EVERY_S
        self.start = self.last = time.perf_counter()
        self.shown = False

    def due(self, now: float) -> bool:
        """Whether a periodic update at `now` (perf_counter) should be shown; if so, it is counted as shown."""
        if now - self.last >= self.every:
            self.last = now
            return True
        return False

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


class Progress(StatusLine):
    """Simulated time, share done and speed of a run."""

    def __init__(self, total_steps: int, dt: float, enabled: bool = True, label: str = "",
                 stream: TextIO | None = None):
        super().__init__(enabled, stream)
        self.total, self.dt, self.label = total_steps, dt, label

    def line(self, step: int, now: float) -> str:
        rate = step / max(now - self.start, 1e-9)
        return (f"{self.label}t = {step * self.dt:7.2f} / {self.total * self.dt:.2f} s "
                f"({100 * step / max(self.total, 1):5.1f} %)  {rate:8.0f} steps/s  {rate * self.dt:6.1f}x real time")

    def update(self, step: int) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if self.due(now):
            self.show(self.line(step, now))
