"""The `fleet` command line (docs/architecture.md): run, report, replay, recover, and the single nodes."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from fleet.scenario import ScenarioError, default_scenario_path, load_scenario, with_overrides
from launch.zsession import positive_number


def _summary_json(summary: dict) -> str:
    return json.dumps(summary, indent=2, allow_nan=False)  # NaN is not JSON: a summary holds None instead


def cmd_run(a: argparse.Namespace) -> int:
    from launch.inprocess import run_inprocess
    from launch.runinfo import new_run_dir, run_metadata
    from logging_tools.mcap_io import RunWriter

    source = str(a.scenario or default_scenario_path())
    try:
        sc, text = load_scenario(source)
        if (a.duration, a.mode, a.speed) != (None, None, None):
            sc, text = with_overrides(sc, source, duration=a.duration, mode=a.mode, speed=a.speed)
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    mode = sc.timing.mode
    if a.engine == "distributed":
        from launch.launcher import launch

        a.node_mode = a.node_mode or "peer"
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
    from launch.inprocess import unsupported_faults

    needs_processes = unsupported_faults(sc)
    if needs_processes:
        print(f"error: faults {', '.join(needs_processes)} act on processes and links; "
              "run them with --engine distributed", file=sys.stderr)
        return 2
    try:
        run, rdir = new_run_dir(a.out, sc.name, a.run_name)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    w = RunWriter.for_scenario(rdir / "run.mcap", sc, text, run_metadata(sc, run, "inprocess", mode))
    try:
        res = run_inprocess(sc, run, lambda k, d, ns: w.write(k, d, ns, ns), progress=not a.quiet)
    except KeyboardInterrupt:
        print(f"interrupted; partial run kept in {rdir}", file=sys.stderr)
        return 130
    finally:
        w.close()  # a valid file up to where the run got, whatever stopped it
    from logging_tools.figure import figure_line
    from logging_tools.report import format_report, summarize

    # The report `fleet report` makes of the file, from the engine's own arrays (a test checks they agree)
    data = res.run_data(sc, rdir / "run.mcap", text, w.topic_counts)
    summary = summarize(data)
    summary.update({"run": run, "engine": "inprocess", "mode": mode, "wall_time_s": res.wall_s,
                    "realtime_factor": sc.timing.duration / res.wall_s if res.wall_s > 0 else None})
    (rdir / "summary.json").write_text(_summary_json(summary))
    print(format_report(summary))
    print(f"wall time {res.wall_s:.2f} s ({summary['realtime_factor']:.1f}x real time); run in {rdir}")
    print(figure_line(data, rdir / "run.svg"))
    print(f"replay it: fleet replay {rdir / 'run.mcap'}")
    return 0


def cmd_report(a: argparse.Namespace) -> int:
    from logging_tools.mcap_io import RunReadError, read_run
    from logging_tools.report import format_report, summarize

    try:
        data = read_run(a.mcap)
        summary = summarize(data)
    except (RunReadError, ScenarioError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(_summary_json(summary) if a.json else format_report(summary))
    return 0


def cmd_recover(a: argparse.Namespace) -> int:
    from logging_tools.mcap_io import RunReadError, recover

    try:
        n, complete = recover(a.mcap, a.output)
    except (RunReadError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"{'file was complete; ' if complete else ''}wrote {n} messages to {a.output}")
    return 0


def cmd_replay(a: argparse.Namespace) -> int:
    from logging_tools.mcap_io import RunReadError
    from logging_tools.replay import replay

    try:
        out = replay(a.mcap, a.output, spawn=a.spawn)
    except (RunReadError, ScenarioError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0


def cmd_figure(a: argparse.Namespace) -> int:
    from logging_tools.figure import KINDS, write_figure
    from logging_tools.mcap_io import RunReadError, read_run

    out = Path(a.output) if a.output else Path(a.mcap).with_suffix(".svg")
    try:
        path = write_figure(read_run(a.mcap, kinds=KINDS), out)
    except (RunReadError, ScenarioError, OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0


def _positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {n}")
    return n


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fleet", description="fleetsim: guided leader-follower ship formations")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run a scenario (default: the paper's case study)")
    r.add_argument("scenario", nargs="?", help="scenario TOML (default scenarios/paper.toml)")
    r.add_argument("--out", default="runs", help="directory for run folders (default runs/)")
    r.add_argument("--engine", choices=["distributed", "inprocess"], default="distributed")
    r.add_argument("--mode", choices=["lockstep", "realtime"], default=None)
    r.add_argument("--speed", type=positive_number, default=None,
                   help="realtime: simulated seconds per wall second")
    r.add_argument("--duration", type=positive_number, default=None, help="override the scenario's duration (s)")
    r.add_argument("--listen", default=None, help="hub endpoint (default tcp/127.0.0.1:<free port>)")
    r.add_argument("--run-name", default=None, help="run name (default: <scenario>-<date>-<time>)")
    r.add_argument("--vessels-per-process", type=_positive_int, default=None,
                   help="group K vessel controllers in one process (default 1)")
    r.add_argument("--node-mode", choices=["peer", "client"], default=None,
                   help="Zenoh mode of the nodes (peer: measured faster on one host; client: through the hub)")
    r.add_argument("--rerun", action="store_true", help="stream a live view to a Rerun viewer")
    r.add_argument("--rerun-save", default=None, help=argparse.SUPPRESS)  # live view into a file (tests)
    r.add_argument("--quiet", action="store_true", help="no progress lines")
    r.set_defaults(func=cmd_run)
    rp = sub.add_parser("report", help="the summary table of a recorded run")
    rp.add_argument("mcap")
    rp.add_argument("--json", action="store_true")
    rp.set_defaults(func=cmd_report)
    rv = sub.add_parser("recover", help="rewrite a cut MCAP file (no footer) into a valid one")
    rv.add_argument("mcap")
    rv.add_argument("-o", "--output", required=True)
    rv.set_defaults(func=cmd_recover)
    rl = sub.add_parser("replay", help="open a recorded run in Rerun (or write RUN.rrd)")
    rl.add_argument("mcap")
    rl.add_argument("-o", "--output", default=None)
    rl.add_argument("--spawn", action="store_true", help="spawn a Rerun viewer")
    rl.set_defaults(func=cmd_replay)
    rf = sub.add_parser("figure", help="draw a recorded run as an SVG picture (map and formation errors)")
    rf.add_argument("mcap")
    rf.add_argument("-o", "--output", default=None, help="SVG file (default: beside the MCAP, RUN.svg)")
    rf.set_defaults(func=cmd_figure)
    try:
        from launch.nodes import add_node_parsers

        add_node_parsers(sub)
    except ImportError:
        pass
    return p


def main(argv: list[str] | None = None) -> int:
    import zenoh

    from fleet.messages import NonFiniteError

    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except NonFiniteError as exc:
        print(f"error: the simulation diverged ({exc}); no non-finite number is ever sent", file=sys.stderr)
        return 3
    except (ScenarioError, TimeoutError, ConnectionError, ValueError, zenoh.ZError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

