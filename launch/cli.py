"""The `fleet` command line (docs/architecture.md): run, report, replay, recover, and the single nodes."""

from __future__ import annotations

import argparse
import os
import signal
import sys
import time
from pathlib import Path

from fleet.scenario import ScenarioError
from fleet.scenario_toml import (
    default_scenario_path,
    find_scenario,
    load_scenario,
    scenario_not_found,
    shipped_scenarios,
    with_overrides,
)
from launch import exitcodes
from launch.zsession import positive_int, positive_number
from logging_tools.viewer import VIEWER_WAIT_S


def cmd_run(a: argparse.Namespace) -> int:
    from launch.inprocess import run_inprocess
    from launch.runinfo import new_run_dir, run_metadata
    from logging_tools.mcap_io import RunWriter, StepSink

    a.out = str(Path(a.out).resolve())  # once, before any child starts: children run elsewhere
    source = str(a.scenario or default_scenario_path())
    if not os.path.exists(source) and Path(source).parent == Path("."):  # a name, neither a file nor shipped
        print(f"error: {scenario_not_found(source)}", file=sys.stderr)
        return exitcodes.BAD_INPUT
    try:
        sc, text = load_scenario(source)
        if (a.duration, a.mode, a.speed) != (None, None, None):
            sc, text = with_overrides(sc, source, duration=a.duration, mode=a.mode, speed=a.speed)
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exitcodes.BAD_INPUT
    mode = sc.timing.mode
    if a.engine == "distributed":
        from launch.launcher import launch

        if not a.no_auth and a.node_mode == "peer":
            print("error: an authenticated run's nodes are Zenoh clients (the hub enforces who may say what; "
                  "peer links would bypass it): drop --node-mode peer, or add --no-auth", file=sys.stderr)
            return 2
        a.node_mode = a.node_mode or ("peer" if a.no_auth else "client")
        a.vessels_per_process = a.vessels_per_process or 1
        return launch(sc, text, a)
    distributed_only = [flag for flag, given in (("--rerun", a.rerun or a.rerun_save), ("--listen", a.listen),
                                                 ("--node-mode", a.node_mode), ("--speed", a.speed),
                                                 ("--vessels-per-process", a.vessels_per_process)) if given]
    if distributed_only:
        print(f"error: {', '.join(distributed_only)} only apply to the distributed engine "
              "(drop --engine inprocess)", file=sys.stderr)
        return 2
    if mode != "lockstep":
        print("error: the in-process engine runs lockstep only (use --engine distributed for realtime)",
              file=sys.stderr)
        return 2
    from launch.inprocess import external_ships

    if external_ships(sc):
        print(f"error: ships {external_ships(sc)} have an external controller, a process of their own: run them "
              "with --engine distributed", file=sys.stderr)
        return 2
    from launch.stopping import StopRequest

    stop = StopRequest()
    stop.install()
    try:
        run, rdir = new_run_dir(a.out, sc.name, a.run_name)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exitcodes.USAGE
    except OSError as exc:
        print(f"error: cannot make a run directory in {a.out}: {exc.strerror or exc}", file=sys.stderr)
        return exitcodes.OUTPUT_FAILED
    w = RunWriter.for_scenario(rdir / "run.mcap", sc, text, run_metadata(sc, run, "inprocess", mode))
    sink = StepSink(w, sc.timing.dt, lambda _ns: time.time_ns())  # a step's messages in one call
    res = None
    try:
        res = run_inprocess(sc, run, sink, progress=not a.quiet, stop=stop.check)
    except KeyboardInterrupt:
        print(f"{signal.Signals(stop.signum or signal.SIGINT).name}: stopped; partial run kept in {rdir}",
              file=sys.stderr)
        return stop.exit_code
    finally:
        try:
            sink.flush()  # what the engine sent, as one write per message would have
        finally:
            if res is not None and res.recording_cut_at is not None:
                w.cut()  # a recorder_kill: the file as the killed recorder leaves it
            else:
                w.close()  # a valid file up to where the run got, whatever stopped it
    from launch.commands import end_of_run
    from launch.inprocess import fault_free_eta
    from logging_tools.mcap_io import read_run
    from logging_tools.report import summarize

    # The report `fleet report` makes of the file: from the engine's own arrays when every state was
    # answered in time (a test checks they agree), else from the file, as the distributed engine does;
    # and from the file with a sea, whose report compares the recorded b_hat with the states' b_env
    if res.faulted or sc.sea is not None:
        data = read_run(rdir / "run.mcap", quiet=True)
    else:
        data = res.run_data(sc, rdir / "run.mcap", text, w.topic_counts)
    summary = summarize(data, fault_free_eta)
    summary.update({"run": run, "engine": "inprocess", "mode": mode, "wall_time_s": res.wall_s,
                    "realtime_factor": sc.timing.duration / res.wall_s if res.wall_s > 0 else None})
    wall_line = f"wall time {res.wall_s:.2f} s ({summary['realtime_factor']:.1f}x real time); run in {rdir}"
    for line in res.plugin_failures:  # its vessel stopped; the run went on without it, as the distributed one
        print(f"{line}; its vessel stopped, the run went on without it", file=sys.stderr)
    written = end_of_run(summary, data, rdir, rdir / "run.mcap", wall_line)
    return exitcodes.PLUGIN_FAILED if res.plugin_failures and written == 0 else written


def cmd_report(a: argparse.Namespace) -> int:
    from launch import exitcodes
    from launch.commands import summary_json
    from launch.inprocess import fault_free_eta
    from logging_tools.mcap_io import RunReadError, read_run
    from logging_tools.report import format_report, summarize

    try:
        data = read_run(a.mcap)
        summary = summarize(data, fault_free_eta)
    except (RunReadError, ScenarioError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exitcodes.BAD_INPUT
    print(summary_json(summary) if a.json else format_report(summary))
    return exitcodes.OK


def cmd_recover(a: argparse.Namespace) -> int:
    from launch import exitcodes
    from logging_tools.mcap_io import RunReadError, damage_line, recover
    from logging_tools.outputs import OutputError

    try:
        n, reading = recover(a.mcap, a.output)
    except RunReadError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exitcodes.BAD_INPUT
    except OutputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exitcodes.OUTPUT_FAILED
    if n == 0:  # an output with nothing in it is no recovery: say so, and leave no such file behind
        Path(a.output).unlink(missing_ok=True)
        print(f"error: {a.mcap}: no message could be recovered; nothing written", file=sys.stderr)
        return exitcodes.BAD_INPUT
    how = ("file was complete; " if reading.complete else
           "no footer (writer killed?): kept every complete chunk; " if reading.cut else "")
    print(f"{how}wrote {n} messages to {a.output}")
    for line in (damage_line(a.mcap, reading), reading.note and f"{a.mcap}: {reading.note}"):
        if line:
            print(f"warning: {line}", file=sys.stderr)
    return exitcodes.OK


def cmd_replay(a: argparse.Namespace) -> int:
    from launch import exitcodes
    from launch.commands import shown
    from logging_tools.mcap_io import RunReadError
    from logging_tools.outputs import OutputError
    from logging_tools.replay import replay

    # Ctrl-C stops every stage, even where the shell started this with SIGINT ignored (a background job)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        done = replay(a.mcap, a.output, spawn=a.spawn, viewer_wait=a.viewer_wait,
                      headless=a.viewer_headless)
    except (RunReadError, ScenarioError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exitcodes.BAD_INPUT
    except OutputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exitcodes.OUTPUT_FAILED
    open_it = f"`{shown('rerun')} {done.path}`"
    print(f"wrote {done.path} (open it with {open_it})")
    if done.viewer is not None:
        print(f"opened it in a Rerun viewer (pid {done.viewer.pid}, listening on 127.0.0.1:{done.viewer.port} only)")
    elif done.viewer_failed:
        print(f"replay: {done.viewer_failed}; the run is in {done.path}: open it with {open_it} "
              "where there is a display", file=sys.stderr)
        return exitcodes.NO_VIEWER
    return exitcodes.OK


def cmd_figure(a: argparse.Namespace) -> int:
    from launch import exitcodes
    from logging_tools.figure import KINDS, write_figure
    from logging_tools.mcap_io import RunReadError, read_run
    from logging_tools.outputs import OutputError

    out = Path(a.output) if a.output else Path(a.mcap).with_suffix(".svg")
    try:
        data = read_run(a.mcap, kinds=KINDS)
        if data.scenario.sea is not None:  # its sea panels set b_hat against the states' b_env
            data = read_run(a.mcap, kinds=(*KINDS, "guidance"))
    except (RunReadError, ScenarioError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exitcodes.BAD_INPUT
    try:
        path = write_figure(data, out)
    except ValueError as exc:  # nothing to draw
        print(f"error: {exc}", file=sys.stderr)
        return exitcodes.BAD_INPUT
    except OutputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exitcodes.OUTPUT_FAILED
    print(f"wrote {path}")
    return exitcodes.OK


def cmd_scenarios(a: argparse.Namespace) -> int:
    """The shipped scenarios, by name, with their ships and descriptions (what `fleet run NAME` takes)."""
    rows = []
    for f in shipped_scenarios():
        try:
            sc, _ = load_scenario(f)
            rows.append((f.stem, str(len(sc.ships)), sc.description))
        except ScenarioError as exc:  # a shipped file that does not load is said, not skipped
            rows.append((f.stem, "?", f"does not load: {exc}"))
    width = max((len(r[0]) for r in rows), default=4)
    print(f"{'name':<{width}}  ships  description")
    for name, ships, description in rows:
        print(f"{name:<{width}}  {ships:>5}  {description}")
    print(f"run one with `fleet run NAME`; the files are in {shipped_scenarios()[0].parent}" if rows else
          "no shipped scenarios found")
    return exitcodes.OK


def add_viewer_options(p: argparse.ArgumentParser, flag: str) -> None:
    """How long a viewer `flag` starts may take (`logging_tools.viewer.start_viewer`)."""
    p.add_argument("--viewer-wait", type=positive_number, default=VIEWER_WAIT_S, metavar="SECONDS",
                   help=f"{flag}: how long the viewer may take to open its window (default {VIEWER_WAIT_S:g})")
    p.add_argument("--viewer-headless", action="store_true", help=argparse.SUPPRESS)  # a viewer with no window (tests)


def run_file(arg: str) -> str:
    """A recorded run named on the command line: its MCAP file, or its directory (runs/<run>/ holds
    run.mcap)."""
    inside = os.path.join(arg, "run.mcap")  # os.path's tests are False, never raise, where one may not look
    return inside if os.path.isdir(arg) and os.path.isfile(inside) else arg


RUN_HELP = "a run's MCAP file or its directory (runs/<run>/run.mcap or runs/<run>)"


def _version() -> str:
    from launch.runinfo import versions

    v = versions()
    return (f"fleet (fleetsim) {v['fleetsim']}: Python {v['python']}, eclipse-zenoh {v['eclipse-zenoh']}, "
            f"mcap {v['mcap']}, rerun-sdk {v['rerun-sdk']}")


def exit_code_epilog() -> str:
    """The exit codes, from launch.exitcodes.TABLE (docs/cli.md's table is the same)."""
    return "exit codes:\n" + "\n".join(f"  {code:>3}  {meaning}" for code, meaning in exitcodes.TABLE)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fleet", description="fleetsim: guided leader-follower ship formations",
                                epilog=exit_code_epilog(), formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=_version(), help="print the versions and exit")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    r = sub.add_parser("run", help="run a scenario (default: the paper's case study)", epilog=exit_code_epilog(),
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    r.add_argument("scenario", nargs="?", type=lambda arg: str(find_scenario(arg)),
                   help="scenario TOML, or the name of a shipped one (`fleet scenarios` lists them; "
                        "default: paper, the paper's case study)")
    r.add_argument("--out", default="runs", help="directory for run folders (default runs/)")
    r.add_argument("--engine", choices=["distributed", "inprocess"], default="distributed",
                   help="distributed: one OS process per node over Zenoh (default); inprocess: one loop, "
                        "lockstep only, for tests and sweeps")
    r.add_argument("--mode", choices=["lockstep", "realtime"], default=None,
                   help="lockstep: the plant waits for every answer (deterministic); realtime: it steps on "
                        "the wall clock (default: the scenario's timing.mode)")
    r.add_argument("--speed", type=positive_number, default=None,
                   help="realtime: simulated seconds per wall second (default: the scenario's timing.speed, 1 "
                        "unless it says)")
    r.add_argument("--duration", type=positive_number, default=None,
                   help="override the scenario's duration (s; default: its timing.duration)")
    r.add_argument("--listen", default=None, help="hub endpoint (default tcp/127.0.0.1:<free port>)")
    r.add_argument("--run-name", default=None, help="run name (default: <scenario>-<date>-<time>)")
    r.add_argument("--vessels-per-process", type=positive_int, default=None,
                   help="group K vessel controllers in one process (default 1)")
    r.add_argument("--node-mode", choices=["peer", "client"], default=None,
                   help="Zenoh mode of the nodes (peer: direct links between nodes, fewer hops on one host; "
                        "client: through the hub; default: client, peer with --no-auth)")
    r.add_argument("--rerun", action="store_true",
                   help="stream a live view to a Rerun viewer (its server on 127.0.0.1 only); if none opens, "
                        "or it is closed while the run goes, one line says so and the run goes on")
    r.add_argument("--rerun-save", default=None, help=argparse.SUPPRESS)  # live view into a file (tests)
    add_viewer_options(r, "--rerun")
    r.add_argument("--quiet", action="store_true", help="no progress line")
    r.add_argument("--no-auth", action="store_true",
                   help="an open hub: no credentials, no access control (benchmarks, tests of the nodes' own checks)")
    r.set_defaults(func=cmd_run)
    rp = sub.add_parser("report", help="the summary table of a recorded run")
    rp.add_argument("mcap", type=run_file, help=RUN_HELP)
    rp.add_argument("--json", action="store_true", help="the summary as JSON (fields: docs/report-json.md)")
    rp.set_defaults(func=cmd_report)
    rv = sub.add_parser("recover", help="rewrite a cut MCAP file (no footer) into a valid one")
    rv.add_argument("mcap", type=run_file, help="the cut MCAP file, or its run's directory")
    rv.add_argument("-o", "--output", required=True, help="the valid MCAP file to write")
    rv.set_defaults(func=cmd_recover)
    rl = sub.add_parser("replay", help="convert a recorded run for Rerun: write RUN.rrd, or open a viewer")
    rl.add_argument("mcap", type=run_file, help=RUN_HELP)
    rl.add_argument("-o", "--output", default=None,
                    help="the .rrd file to write (default: beside the MCAP, RUN.rrd); it is always written")
    rl.add_argument("--spawn", action="store_true",
                    help="also open a Rerun viewer on the written file (its server on 127.0.0.1 only); if none "
                         f"can be opened, one line says why and it exits {exitcodes.NO_VIEWER}")
    add_viewer_options(rl, "--spawn")
    rl.set_defaults(func=cmd_replay)
    rf = sub.add_parser("figure", help="draw a recorded run as an SVG picture (map and formation errors)")
    rf.add_argument("mcap", type=run_file, help=RUN_HELP)
    rf.add_argument("-o", "--output", default=None, help="SVG file (default: beside the MCAP, RUN.svg)")
    rf.set_defaults(func=cmd_figure)
    sc = sub.add_parser("scenarios", help="list the shipped scenarios with their descriptions")
    sc.set_defaults(func=cmd_scenarios)
    from launch.sweep import add_sweep_parser

    add_sweep_parser(sub)
    from launch.nodes import add_node_parsers

    add_node_parsers(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    import signal

    import zenoh

    from fleet.messages import DivergedError, never_sent
    from logging_tools.outputs import OutputError

    args = build_parser().parse_args(argv)  # a wrong command line exits USAGE (argparse's 2)
    run = getattr(args, "mcap", None)
    if run is not None and os.path.isdir(run):  # run_file found no run.mcap in it
        print(f"error: {run}: Is a directory, and holds no run.mcap; give a run's directory (runs/<run>) or its "
              "MCAP file", file=sys.stderr)
        return exitcodes.BAD_INPUT

    def terminate(_signum: int, _frame: object) -> None:
        raise exitcodes.Terminated

    signal.signal(signal.SIGTERM, terminate)  # nodes install their own
    try:
        return int(args.func(args) or 0)
    except DivergedError as exc:
        print(f"error: the simulation diverged ({exc}); {never_sent(exc)}", file=sys.stderr)
        return exitcodes.DIVERGED
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exitcodes.BAD_INPUT
    except (TimeoutError, ConnectionError, zenoh.ZError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exitcodes.NETWORK
    except OutputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exitcodes.OUTPUT_FAILED
    except ValueError as exc:  # what reaches here is a command-line value a node refused (e.g. --ship a)
        print(f"error: {exc}", file=sys.stderr)
        return exitcodes.USAGE
    except KeyboardInterrupt as exc:
        print("terminated" if isinstance(exc, exitcodes.Terminated) else "interrupted", file=sys.stderr)
        return exitcodes.interrupted_code(exc)


if __name__ == "__main__":
    sys.exit(main())

