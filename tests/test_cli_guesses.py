"""The guesses a newcomer makes work: a run's directory wherever its RUN.mcap is asked for, a shipped
scenario by its name, `fleet scenarios` listing them; every option's help gives its default; every long
command shows progress the same way (stderr, one line redrawn on a terminal, a plain line a second in
a pipe)."""

import argparse
import io
import subprocess
import time
import tomllib

import pytest
from conftest import ROOT
from test_cli import FLEET, _actions, bare_env

from launch import exitcodes
from launch.cli import build_parser
from launch.sweep import SweepProgress

SHIPPED = sorted((ROOT / "scenarios").glob("*.toml"))


def fleet(*args: str, cwd=ROOT, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([FLEET, *args], capture_output=True, text=True, env=bare_env(), cwd=cwd, timeout=timeout)


def test_every_option_says_its_default():
    """An option that takes a value says what it is when not given (flags are off unless given)."""
    silent = [f"{cmd} {'/'.join(a.option_strings)}" for cmd, a in _actions(build_parser())
              if a.option_strings and a.help != argparse.SUPPRESS and a.nargs != 0 and not a.required
              and "default" not in (a.help or "")]
    assert not silent, silent
    node_mode = next(a for cmd, a in _actions(build_parser())
                     if cmd == "fleet run" and "--node-mode" in a.option_strings)
    assert "default: client" in node_mode.help


@pytest.mark.timeout(120)
def test_fleet_scenarios_lists_every_shipped_scenario_with_its_description():
    p = fleet("scenarios", cwd="/")
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    for f in SHIPPED:
        doc = tomllib.loads(f.read_text())
        (line,) = [ln for ln in lines if ln.split()[0] == f.stem]
        assert line.endswith(doc["description"]) and f" {len(doc['ships'])} " in line
    assert len(lines) == len(SHIPPED) + 2  # a header, one line each, where they are


@pytest.fixture(scope="module")
def named_run(tmp_path_factory):
    """`fleet run paper` from a directory without scenarios/: found by its name."""
    d = tmp_path_factory.mktemp("named")
    p = fleet("run", "paper", "--engine", "inprocess", "--duration", "2", "--out", str(d / "runs"), "--quiet", cwd=d)
    assert p.returncode == 0, p.stderr
    (rdir,) = list((d / "runs").iterdir())
    return d, rdir


def test_fleet_run_finds_a_shipped_scenario_by_name(named_run):
    _, rdir = named_run
    assert rdir.name.startswith("paper-")
    from logging_tools.mcap_io import read_run

    data = read_run(rdir / "run.mcap", quiet=True)
    assert data.scenario_text.startswith(f"# {ROOT / 'scenarios' / 'paper.toml'}, with --duration 2")


@pytest.mark.timeout(120)
def test_an_unknown_scenario_name_suggests_the_nearest_and_exits_4(tmp_path):
    p = fleet("run", "papr", "--out", str(tmp_path / "runs"), cwd=tmp_path)
    assert p.returncode == exitcodes.BAD_INPUT
    assert p.stderr.count("\n") == 1 and "did you mean `paper`?" in p.stderr
    assert not (tmp_path / "runs").exists()


@pytest.mark.timeout(300)
def test_every_command_that_takes_run_mcap_takes_the_run_directory(named_run, tmp_path):
    _, rdir = named_run
    by_file, by_dir = fleet("report", "--json", str(rdir / "run.mcap")), fleet("report", "--json", str(rdir))
    assert by_file.returncode == by_dir.returncode == 0, by_dir.stderr
    assert by_dir.stdout == by_file.stdout
    fig = fleet("figure", str(rdir))
    assert fig.returncode == 0, fig.stderr
    assert (rdir / "run.svg").read_bytes().startswith(b"<?xml") or b"<svg" in (rdir / "run.svg").read_bytes()[:500]
    rep = fleet("replay", str(rdir))
    assert rep.returncode == 0, rep.stderr
    assert (rdir / "run.rrd").stat().st_size > 1000
    rec = fleet("recover", str(rdir), "-o", str(tmp_path / "fixed.mcap"))
    assert rec.returncode == 0, rec.stderr
    assert (tmp_path / "fixed.mcap").stat().st_size > 1000
    empty = tmp_path / "empty"
    empty.mkdir()
    bad = fleet("report", str(empty))  # a directory that holds no run: one line, exit 4
    assert bad.returncode == exitcodes.BAD_INPUT and bad.stderr.count("\n") == 1
    assert bad.stderr == f"error: {empty}: Is a directory, and holds no run.mcap; give a run's directory " \
                         "(runs/<run>) or its MCAP file\n"


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.mark.timeout(60)
def test_sweep_progress_follows_the_one_convention():
    tty, pipe = _Tty(), io.StringIO()
    for stream in (tty, pipe):
        prog = SweepProgress(3, 0, stream=stream)
        prog.update(1, {"ok": 1})
        deadline = time.monotonic() + 30
        while stream.getvalue().count("1/3 runs") < 2 and time.monotonic() < deadline:
            time.sleep(0.05)  # the line a second, when nothing finishes
        prog.update(3, {"ok": 2, "diverged": 1})
        prog.close()
    shown = tty.getvalue()
    assert "\n" not in shown and shown.endswith("\x1b[K")  # one line, redrawn and erased at the end
    assert "sweep: 3/3 runs, 1 not ok (1 diverged)" in shown
    lines = pipe.getvalue().splitlines()
    assert "\x1b" not in pipe.getvalue() and len([ln for ln in lines if "1/3 runs" in ln]) >= 2
    assert lines[-1].startswith("sweep: 3/3 runs, 1 not ok (1 diverged)")


def test_an_installed_copy_finds_the_shipped_scenarios_under_its_prefix(tmp_path, monkeypatch):
    """A wheel puts scenarios/ in <prefix>/share/fleetsim/scenarios (pyproject's data-files); without
    a source tree beside the package, that is where `fleet run NAME` looks."""
    import sys

    from fleet import scenario_toml

    data_files = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["data-files"]
    shipped = sorted({p.parent.relative_to(ROOT).as_posix() for p in (ROOT / "scenarios").rglob("*.toml")})
    assert data_files == {f"share/fleetsim/{d}": [f"{d}/*.toml"] for d in shipped}  # every folder of them
    installed = tmp_path / "prefix" / "share" / "fleetsim" / "scenarios"
    (installed / "sweeps").mkdir(parents=True)
    (installed / "paper.toml").write_text((ROOT / "scenarios" / "paper.toml").read_text())
    (installed / "sweeps" / "study.toml").write_text("")
    monkeypatch.setattr(scenario_toml, "__file__", str(tmp_path / "site-packages" / "fleet" / "scenario_toml.py"))
    monkeypatch.setattr(sys, "prefix", str(tmp_path / "prefix"))
    monkeypatch.chdir(tmp_path)
    assert scenario_toml.find_scenario("paper") == installed / "paper.toml"
    assert scenario_toml.find_scenario("study", "sweeps") == installed / "sweeps" / "study.toml"
    assert scenario_toml.shipped_scenarios() == [installed / "paper.toml"]
    assert scenario_toml.find_scenario("nothing") == scenario_toml.FsPath("nothing")  # left for its reader
