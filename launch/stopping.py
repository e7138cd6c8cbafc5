"""Stopping on SIGINT/SIGTERM/SIGHUP without ever being cut short by the next one."""

from __future__ import annotations

import signal
import threading

from launch import exitcodes


class StopRequest:
    """SIGINT and SIGTERM, any number of them at any moment, only ask the launcher to stop: the
    first one's number is kept (the exit code says which), the rest change nothing, and no
    exception ever cuts the stopping of the fleet short."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self.event = threading.Event()

    def __call__(self, signum: int, _frame: object) -> None:
        if self.signum is None:
            self.signum = signum
        self.event.set()

    def install(self) -> None:
        signal.signal(signal.SIGINT, self)
        signal.signal(signal.SIGTERM, self)
        # a closed terminal (or ssh session) is a request to stop like SIGTERM: the fleet is stopped
        # in order, the report written and the credentials deleted, never a bare death with 129
        signal.signal(signal.SIGHUP, self)

    @property
    def exit_code(self) -> int:
        return exitcodes.TERMINATED if self.signum in (signal.SIGTERM, signal.SIGHUP) else exitcodes.INTERRUPTED

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name if self.signum else ""

    def check(self) -> None:
        """Raise KeyboardInterrupt here, at a point the caller chose, if a stop was asked for."""
        if self.event.is_set():
            raise KeyboardInterrupt
