"""The `fleet` command's exit codes: one meaning each, so scripts and sweeps can tell failures apart."""

from __future__ import annotations

OK = 0
RUN_FAILED = 1  # a node died unexpectedly or the run could not finish
USAGE = 2  # the command line itself is wrong (argparse's own code)
DIVERGED = 3  # the simulation produced a non-finite number
BAD_INPUT = 4  # a scenario, sweep or recorded file that is invalid, unreadable or damaged beyond use
OUTPUT_FAILED = 5  # an output could not be written (unwritable path, disk full, name taken)
NETWORK = 6  # the hub could not be reached, or a peer did not answer in time
NO_VIEWER = 7  # `replay --spawn`: no viewer could be opened; the .rrd was written all the same
PLUGIN_FAILED = 8  # a ship's plug-in controller failed: its vessel stopped, the run went on without it
INTERRUPTED = 130  # SIGINT (Ctrl-C): 128 + 2
TERMINATED = 143  # SIGTERM: 128 + 15

TABLE = (
    (OK, "the run completed (or the file was read) as asked"),
    (RUN_FAILED, "a node died unexpectedly or the run could not finish"),
    (USAGE, "the command line is wrong"),
    (DIVERGED, "the simulation diverged (a non-finite number)"),
    (BAD_INPUT, "an input file is invalid, unreadable or damaged beyond use"),
    (OUTPUT_FAILED, "an output could not be written"),
    (NETWORK, "the hub could not be reached or a peer did not answer"),
    (NO_VIEWER, "replay --spawn: no viewer could be opened (the .rrd was written; the line says how to open it)"),
    (PLUGIN_FAILED, "a ship's plug-in controller failed: its vessel stopped, the run went on without it and "
                    "its file is complete"),
    (INTERRUPTED, "interrupted (SIGINT)"),
    (TERMINATED, "terminated (SIGTERM)"),
)


class Terminated(KeyboardInterrupt):
    """Raised by a SIGTERM handler: stops a command as Ctrl-C does, and it exits TERMINATED."""


def interrupted_code(exc: KeyboardInterrupt) -> int:
    return TERMINATED if isinstance(exc, Terminated) else INTERRUPTED
