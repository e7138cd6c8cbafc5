"""Scenario files: every rule gets its own clear error naming the field, and nothing is left behind."""

import re
import subprocess
import sys

import msgspec
import pytest
from conftest import ROOT

from fleet.scenario import ScenarioError
from fleet.scenario_toml import load_scenario, parse_scenario, scenario_toml, with_overrides

PAPER = (ROOT / "scenarios" / "paper.toml").read_text()


def sub(pattern: str, repl: str, text: str = PAPER, count: int = 1) -> str:
    new, n = re.subn(pattern, repl, text, count=count, flags=re.M)
    assert n, pattern
    return new


BAD = {
    "sigma out of range": (sub(r"^sigma = 0.9", "sigma = 1.5"), r"\$\.gains\.sigma: must be in \(0, 1\]"),
    "sigma zero": (sub(r"^sigma = 0.9", "sigma = 0.0"), r"gains\.sigma"),
    "delta_e not positive": (sub(r"^delta_e = 1.0", "delta_e = 0.0"), r"gains\.delta_e: must be > 0"),
    "delta_omega not positive": (sub(r"^delta_omega = 1.0", "delta_omega = -1.0"), r"gains\.delta_omega"),
    "k_psi not positive": (sub(r"^k_psi = 10.0", "k_psi = -1.0"), r"gains\.k_psi: must be > 0"),
    "gamma not positive": (sub(r"^gamma = 100.0", "gamma = 0.0"), r"gains\.gamma: must be > 0"),
    "K_nu not symmetric": (sub(r"^K_nu = .*$", "K_nu = [[10.0, 1.0, 0.0], [0.0, 10.0, 0.0], [0.0, 0.0, 10.0]]"),
                           r"gains\.K_nu: must be symmetric"),
    "Gamma not positive definite": (
        sub(r"^Gamma = .*$", "Gamma = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]]"),
        r"gains\.Gamma: must be positive definite"),
    "U_1 not positive": (sub(r"^speed = 0.25", "speed = 0.0"), r"leader\.speed: must be > 0"),
    "dt not positive": (sub(r"^dt = 0.01", "dt = 0.0"), r"timing\.dt: must be > 0"),
    "duration not a multiple of dt": (sub(r"^duration = 200.0", "duration = 200.005"),
                                      r"timing\.duration: must be a whole multiple of timing\.dt"),
    "duplicate slot": (sub(r"slot = \[0.0, 0.0\]", "slot = [-2.0, -2.0]"), r"ships\[1\]\.slot: no two formation slots"),
    "duplicate ship id": (sub(r"^id = 2", "id = 1"), r"ships\[1\]\.id: ship ids must be unique"),
    "unknown ship model": (sub(r"^id = 2", 'id = 2\nmodel = "titanic"'), r"ships\[1\]\.model: unknown ship model"),
    "unknown field": (sub(r"^dt = 0.01", "dt = 0.01\ndurtion = 3.0"), r"unknown field `durtion`"),
    "wrong type": (sub(r"^dt = 0.01", 'dt = "fast"'), r"Expected `float`, got `str` - at `\$\.timing\.dt`"),
    "unknown path kind": (sub(r'^kind = "sinusoid"', 'kind = "spiral"'),
                          r"Invalid value 'spiral' - at `\$\.path\.kind`"),
    "spline with too few waypoints": (
        PAPER.split("[path]")[0] + '[path]\nkind = "waypoints"\nwaypoints = [[0.0, 0.0], [10.0, 0.0]]\n\n[leader]'
        + PAPER.split("[leader]")[1],
        r"path\.waypoints: a C2 spline needs at least 3 waypoints"),
    "TOML syntax error": (sub(r"^dt = 0.01", "dt = = 0.01"), r"TOML syntax error: .*line 33"),
    "disturbance both ways": (sub(r"^from_deg = 0.0.*$", "from_deg = 0.0\nvector = [1.0, 0.0, 0.0]"),
                              r"disturbance: give either `vector` or `magnitude` \+ `from_deg`, not both"),
    "gamma too large for dt": (sub(r"^dt = 0.01", "dt = 0.02"), r"gains\.gamma: gamma \* dt must be <= 1"),
    # TOML admits nan and inf: every number is checked, wherever it is
    "nan initial state": (sub(r"^eta0 = \[3.0,", "eta0 = [nan,"),
                          r"\$\.ships\[0\]\.eta0\[0\]: must be a finite number of magnitude <= 1e\+09, got nan"),
    "infinite disturbance": (sub(r"^magnitude = 1.0", "magnitude = inf"),
                             r"\$\.disturbance\.magnitude: must be a finite"),
    "nan thrust limit": (sub(r"^eta0 = \[3.0, -7.0, 0.3\]", "eta0 = [3.0, -7.0, 0.3]\nthrust_limit = [nan, 1, 1]"),
                         r"\$\.ships\[0\]\.thrust_limit\[0\]: must be a finite"),
    "absurd slot": (sub(r"slot = \[0.0, 0.0\]", "slot = [0.0, 1e300]"),
                    r"\$\.ships\[1\]\.slot\[1\]: must be a finite"),
    "nan leader start": (sub(r"^varpi0 = 0.0", "varpi0 = nan"), r"\$\.leader\.varpi0: must be a finite"),
}


@pytest.mark.parametrize("case", BAD)
def test_bad_scenario_gets_its_specific_error(case):
    text, pattern = BAD[case]
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(text, "bad.toml")
    assert re.search(pattern, str(exc.value)), str(exc.value)
    assert str(exc.value).startswith("bad.toml")


def test_path_doubling_back_breaks_regularity():
    head, tail = PAPER.split("[path]")[0], "[leader]" + PAPER.split("[leader]")[1]
    text = head + '[path]\nkind = "waypoints"\nwaypoints = [[0.0, 0.0], [10.0, 0.0], [0.0, 0.0001]]\n' + tail
    with pytest.raises(ScenarioError, match=r"\$\.path: \|p'\| must stay >= 0.01 \(regular parameterization, A.1\)"):
        parse_scenario(text, "cusp.toml")


def test_paper_scenario_is_the_case_study(paper):
    sc, _ = paper
    assert sc.ship_ids == [1, 2, 3]
    assert [s.slot for s in sc.ships] == [(-2.0, -2.0), (0.0, 0.0), (-2.0, 2.0)]
    assert list(sc.b()) == [-1.0, 0.0, 0.0]
    assert sc.steps == 20000 and sc.timing.dt == 0.01
    g = sc.gains
    assert (g.k_psi, g.gamma, g.delta_e, g.delta_omega, g.sigma, sc.leader.speed) == (10, 100, 1, 1, 0.9, 0.25)


SHIPPED = sorted(p.stem for p in (ROOT / "scenarios").glob("*.toml"))


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_scenarios_load_and_survive_a_toml_round_trip(name):
    sc, _ = load_scenario(ROOT / "scenarios" / f"{name}.toml")
    text = scenario_toml(sc, "header\nlines")
    assert text.startswith("# header\n# lines\n")
    assert parse_scenario(text) == sc


def test_command_line_overrides_are_applied_to_the_decoded_scenario():
    # a header with a comment, an inline table: editing the text line by line would break on these
    text = PAPER.replace("[timing]", "[timing]   # the clock")
    sc = parse_scenario(text, "p.toml")
    new, out = with_overrides(sc, "p.toml", duration=40.0, mode="realtime", speed=None)
    assert (new.timing.duration, new.timing.mode, new.timing.speed) == (40.0, "realtime", sc.timing.speed)
    assert msgspec.structs.replace(new, timing=sc.timing) == sc  # nothing else changed
    assert parse_scenario(out) == new
    assert "with --duration 40.0 --mode realtime set on the command line" in out
    with pytest.raises(ScenarioError, match=r"p\.toml with --duration 40\.005: \$\.timing\.duration: must be a whole"):
        with_overrides(sc, "p.toml", duration=40.005)
    with pytest.raises(ScenarioError, match=r"with --mode sideways: .*mode"):
        with_overrides(sc, "p.toml", mode="sideways")
    with pytest.raises(ScenarioError, match=r"faults\[0\]\.t: must be within the run"):
        with_overrides(parse_scenario(PAPER + '[[faults]]\nkind = "kill"\nship = 1\nt = 50.0\n'), "p", duration=20.0)


def test_recorded_toml_keeps_any_text():
    # (a run's name follows the naming rule; its description may hold any text)
    odd = PAPER.replace(
        'description = "Paper case study', 'description = "paper 🚢 ü a \\"quote\\", \\\\, \\t: Paper case study')
    sc = parse_scenario(odd)
    new, text = with_overrides(sc, "odd\x7fpath\x01.toml", duration=10.0)  # the source path is in a comment
    assert parse_scenario(text) == new and new.description.startswith('paper 🚢 ü a "quote", \\, \t:')


@pytest.mark.parametrize("duration, message", [(1e-9, "must be 1 to 10,000,000 steps"),
                                               (5e8, "must be 1 to 10,000,000 steps of timing.dt = 0.01, got")])
def test_a_run_has_at_least_one_step_and_not_more_than_fit(duration, message):
    with pytest.raises(ScenarioError, match=message):
        with_overrides(parse_scenario(PAPER), "p.toml", duration=duration)


@pytest.mark.parametrize("args, message", [
    (["--duration", "inf"], "--duration: must be a finite number > 0, got inf"),
    (["--duration", "-3"], "--duration: must be a finite number > 0, got -3"),
    (["--speed", "fast"], "--speed: not a number: 'fast'"),
    (["--vessels-per-process", "0"], "--vessels-per-process: must be >= 1, got 0"),
    (["--engine", "inprocess", "--rerun"], "--rerun only apply to the distributed engine"),
    (["--engine", "inprocess", "--vessels-per-process", "3", "--node-mode", "client"],
     "--node-mode, --vessels-per-process only apply to the distributed engine"),
])
def test_bad_command_line_values_get_a_clear_error(tmp_path, args, message):
    p = subprocess.run([sys.executable, "-m", "launch.cli", "run", "--out", str(tmp_path), *args],
                       capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert p.returncode == 2
    assert message in p.stderr and "Traceback" not in p.stderr
    assert not any(tmp_path.iterdir())


FAULTS_BAD = {
    "unknown kind": ('[[faults]]\nkind = "meteor"\nship = 1\nt = 5.0\n', r"Invalid value 'meteor'"),
    "time outside the run": ('[[faults]]\nkind = "kill"\nship = 1\nt = 500.0\n',
                             r"faults\[0\]\.t: must be within the run"),
    "no such ship": ('[[faults]]\nkind = "kill"\nship = 9\nt = 5.0\n', r"faults\[0\]\.ship: no ship with id 9"),
    "restart without kill": ('[[faults]]\nkind = "restart"\nship = 1\nt = 5.0\n',
                             r"faults\[0\]: restart of ship 1 without an earlier kill"),
    "probability out of range": (
        '[[faults]]\nkind = "command_loss"\nship = 1\nt = 5.0\nduration = 1.0\nprobability = 1.5\n',
        r"faults\[0\]\.probability: must be in \[0, 1\]"),
}


@pytest.mark.parametrize("case", FAULTS_BAD)
def test_bad_fault_gets_a_clear_error(case):
    block, pattern = FAULTS_BAD[case]
    with pytest.raises(ScenarioError, match=pattern):
        parse_scenario(PAPER + "\n" + block, "faults.toml")


def test_bad_scenario_on_the_command_line_leaves_no_run_directory(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(BAD["sigma out of range"][0])
    out = tmp_path / "runs"
    p = subprocess.run([sys.executable, "-m", "launch.cli", "run", str(bad), "--engine", "inprocess",
                        "--out", str(out)], capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 4  # bad input (launch/exitcodes.py)
    assert "gains.sigma: must be in (0, 1]" in p.stderr
    assert "Traceback" not in p.stderr
    assert not out.exists() or not any(out.iterdir())
    missing = subprocess.run([sys.executable, "-m", "launch.cli", "run", str(tmp_path / "nope.toml"),
                              "--engine", "inprocess", "--out", str(out)], capture_output=True, text=True, cwd=ROOT)
    assert missing.returncode == 4 and "cannot read scenario file" in missing.stderr


def test_a_diverging_run_stops_with_a_clear_error_and_a_valid_file(tmp_path):
    """Gains that pass every rule can still blow the sampled loop up: the run says so, sends no NaN."""
    from mcap.reader import make_reader

    f = tmp_path / "wild.toml"
    f.write_text(sub(r"^k_psi = 10.0", "k_psi = 1e6").replace("duration = 200.0", "duration = 5.0"))
    out = tmp_path / "runs"
    p = subprocess.run([sys.executable, "-m", "launch.cli", "run", str(f), "--engine", "inprocess", "--out", str(out),
                        "--quiet"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert p.returncode == 3, p.stderr
    assert "error: the simulation diverged (" in p.stderr and "Traceback" not in p.stderr
    (run,) = list(out.iterdir())
    with open(run / "run.mcap", "rb") as fh:
        assert make_reader(fh).get_summary().statistics.message_count > 0
    rep = subprocess.run([sys.executable, "-m", "launch.cli", "report", str(run / "run.mcap")], capture_output=True,
                         text=True, cwd=ROOT, timeout=60)
    assert rep.returncode == 0 and "note: the run stopped at step" in rep.stdout and "before its end" in rep.stdout
