"""Controllers users bring (docs/plugins.md): a plug-in `module:Factory` / `file.py:Factory` checked
at load, run by the vessel machine in both engines, every way it can fail stopping its vessel alone
(one line naming the ship and the plug-in, exit code 8, the run going on, the file valid), and a
controller of another language joining through Zenoh and JSON alone on an authenticated run.

The commands a plug-in's ship got are checked against the example's law evaluated here, on the
states the file recorded, by a fresh instance of it: an independent evaluation of what it answers."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import msgspec
import pytest
from fleetrun import ROOT, by_ship, fleet, run_dir, summary

from fleet import messages as m
from fleet.plugins import PluginError, load_factory
from fleet.scenario import ScenarioError
from fleet.scenario_toml import load_scenario, parse_scenario
from fleet.vessel_machine import CONTROLLER_FAILED, VesselMachine
from launch import exitcodes

EXAMPLES = ROOT / "examples"
sys.path.insert(0, str(EXAMPLES))
from pd_controller import SlotPD  # noqa: E402

BASE = """
name = "plug"
[path]
kind = "line"
origin = [0.0, 0.0]
heading_deg = 0.0
[leader]
speed = 0.25
[disturbance]
vector = [0.0, 0.0, 0.0]
[timing]
dt = 0.01
duration = {duration}
[[ships]]
id = 1
slot = [0.0, -2.0]
eta0 = [0.0, -3.0, 0.0]
[[ships]]
id = 2
slot = [0.0, 2.0]
eta0 = [-1.0, 3.0, 0.2]
model = "{model}"
controller = {controller}
"""

PD = f"{EXAMPLES / 'pd_controller.py'}:SlotPD"

# Plug-ins that fail, each one way (the failure comes at step FAIL_AT of ship 2, or at its first step)
FAIL_AT = 30
BAD = f'''
import math
FAIL_AT = {FAIL_AT}

class Answers:  # answers [0, 0, 0] until FAIL_AT, then `then`
    def __init__(self, then):
        self.then = then
    def answer(self, step, t, eta, nu):
        return self.then(step) if step >= FAIL_AT else [0.0, 0.0, 0.0]

def raises(step):
    raise ZeroDivisionError("the plug-in divided by zero")

def Raises(ship, sc): return Answers(raises)
def TwoNumbers(ship, sc): return Answers(lambda s: [1.0, 2.0])
def NotAList(ship, sc): return Answers(lambda s: "fast")
def Nothing(ship, sc): return Answers(lambda s: None)
def Boolean(ship, sc): return Answers(lambda s: [True, 0.0, 0.0])
def NaN(ship, sc): return Answers(lambda s: [math.nan, 0.0, 0.0])
def Infinite(ship, sc): return Answers(lambda s: [0.0, 0.0, math.inf])
def Sway(ship, sc): return Answers(lambda s: [1.0, 0.5, 0.0])
def Huge(ship, sc): return Answers(lambda s: [1e9, 0.0, 0.0])

def FactoryRaises(ship, sc):
    raise RuntimeError("no gains for ship %d" % ship)

class NoAnswer:
    def __init__(self, ship, sc): pass

class BadTelemetry(Answers):
    def __init__(self, ship, sc): super().__init__(lambda s: [0.0, 0.0, 0.0])
    def telemetry(self): return {{"e": math.nan}}

class SlashName(Answers):
    def __init__(self, ship, sc): super().__init__(lambda s: [0.0, 0.0, 0.0])
    def telemetry(self): return {{"../map": 1.0}}

class TelemetryNotADict(Answers):
    def __init__(self, ship, sc): super().__init__(lambda s: [0.0, 0.0, 0.0])
    def telemetry(self): return [1.0]
'''

# factory -> (the words of its line, fails at its first step)
MODES = {
    "Raises": ("raised in answer at step 30: ZeroDivisionError: the plug-in divided by zero", False),
    "TwoNumbers": ("answered step 30 with [1.0, 2.0], not a list of three numbers", False),
    "NotAList": ("answered step 30 with 'fast', not a list of three numbers", False),
    "Nothing": ("answered step 30 with None, not a list of three numbers", False),
    "Boolean": ("answered step 30 with [True, 0.0, 0.0], not a list of three numbers", False),
    "NaN": ("answered step 30 with a non-finite number [nan, 0.0, 0.0]", False),
    "Infinite": ("answered step 30 with a non-finite number [0.0, 0.0, inf]", False),
    "Huge": ("beyond the hull's physical bound", False),
    "FactoryRaises": ("raised in its factory: RuntimeError: no gains for ship 2", True),
    "NoAnswer": ("made an object without an answer(step, t, eta, nu) method", True),
    "BadTelemetry": ("gave telemetry e = nan at step 0, not a finite number", True),
    "TelemetryNotADict": ("gave telemetry [1.0] at step 0, not a dict", True),
    "SlashName": ("gave a telemetry name '../map' at step 0, not 1 to 32 letters, digits", True),
}


def scenario_text(controller: str, duration: float = 0.5, model: str = "cybership2") -> str:
    return BASE.format(duration=duration, model=model, controller=json.dumps(controller))


@pytest.fixture
def bad_plugins(tmp_path: Path) -> Path:
    f = tmp_path / "bad_plugins.py"
    f.write_text(BAD)
    return f


def states(sc, ship: int, steps: int) -> list[m.ShipState]:
    """Ship `ship` at rest at its start, steps 0..steps-1 (what the machine is fed)."""
    s = sc.ship(ship)
    return [m.ShipState(m.SCHEMA_VERSION, ship, k, k * sc.timing.dt, s.eta0, s.nu0) for k in range(steps)]


# -- every failure mode, through the vessel machine ---------------------------------------------------
@pytest.mark.timeout(60)
@pytest.mark.parametrize("factory", list(MODES))
def test_each_failure_stops_the_vessel_with_one_event_naming_ship_and_plugin(bad_plugins, factory):
    spec = f"{bad_plugins}:{factory}"
    model = "otter" if factory == "Sway" else "cybership2"
    sc = parse_scenario(scenario_text(spec, model=model))
    mach = VesselMachine(sc, [2])
    words, at_start = MODES[factory]
    fail_at = 0 if at_start else FAIL_AT
    cmds, failed = [], []
    for st in states(sc, 2, FAIL_AT + 5):
        mach.state(st)
        for o in mach.take():
            if o.topic == "cmd":
                cmds.append(o.msg)
            elif o.topic == "ship_events" and o.msg.kind == CONTROLLER_FAILED:
                failed.append(o.msg)
    assert [c.step for c in cmds] == list(range(fail_at))  # no command from the failing step on
    assert all(c.tau == (0.0, 0.0, 0.0) for c in cmds)
    (ev,) = failed  # said once, then the machine takes nothing more
    assert (ev.ship, ev.step) == (2, fail_at) and ev.detail["plugin"] == spec
    line = ev.detail["error"]
    assert line.startswith(f"ship 2's controller plug-in {spec!r} ") and words in line, line
    assert "\n" not in line
    assert isinstance(mach.failed, PluginError) and mach.ended


@pytest.mark.timeout(60)
def test_a_sway_force_from_an_otter_is_a_failure_and_from_a_cybership_is_not(bad_plugins):
    spec = f"{bad_plugins}:Sway"
    for model, fails in (("otter", True), ("cybership2", False)):
        sc = parse_scenario(scenario_text(spec, model=model))
        mach = VesselMachine(sc, [2])
        for st in states(sc, 2, FAIL_AT + 1):
            mach.state(st)
        outs = mach.take()
        assert (mach.failed is not None) == fails
        if fails:
            assert "a sway force Y = 0.5 N the hull cannot make" in str(mach.failed)
        else:
            assert [o.msg.tau for o in outs if o.topic == "cmd"][-1] == (1.0, 0.5, 0.0)


def test_a_module_that_does_not_import_is_a_plugin_error(tmp_path):
    f = tmp_path / "broken.py"
    f.write_text("import a_module_nobody_has\n")
    with pytest.raises(PluginError, match=r"ship 4's controller plug-in .*broken.py:F' does not import: "
                                          r"ModuleNotFoundError: No module named 'a_module_nobody_has'"):
        load_factory(4, f"{f}:F")
    with pytest.raises(PluginError, match="does not import: ModuleNotFoundError"):
        load_factory(4, "a_module_nobody_has.sub:F")


# -- checked at load ----------------------------------------------------------------------------------
@pytest.mark.timeout(60)
@pytest.mark.parametrize(("controller", "words"), [
    ("missing.py:F", "does not load: no such file"),
    ("syntax.py:F", "does not import: SyntaxError"),
    ("ok.py:Absent", "does not load: {d}/ok.py has no attribute 'Absent'"),
    ("ok.py:NOT_CALLABLE", "does not load: {d}/ok.py.NOT_CALLABLE is not callable"),
    ("a_module_nobody_has:F", "does not import: ModuleNotFoundError"),
    ("json:NoSuchFactory", "does not load: json has no attribute 'NoSuchFactory'"),
])
def test_a_plugin_is_checked_when_its_scenario_is_loaded(tmp_path, controller, words):
    (tmp_path / "syntax.py").write_text("def F(:\n")
    (tmp_path / "ok.py").write_text("NOT_CALLABLE = 3\ndef F(ship, sc):\n    pass\n")
    f = tmp_path / "s.toml"
    f.write_text(scenario_text(controller))
    with pytest.raises(ScenarioError) as e:
        load_scenario(f)
    line = str(e.value)
    assert "\n" not in line and line.startswith(f"{f}:")
    assert "$.ships[1].controller: ship 2's controller plug-in" in line
    assert words.format(d=tmp_path.resolve()) in line, line


def test_a_controller_that_is_no_spec_is_refused_with_the_forms_it_may_take():
    with pytest.raises(ScenarioError, match=r"\$\.ships\[1\]\.controller: must be \"guided\", .*"
                                            r"\"file.py:Factory\", got 'pd.py'"):
        parse_scenario(scenario_text("pd.py"))
    with pytest.raises(ScenarioError, match=r"ships\[1\]\.command: only a ship whose controller is \"external\""):
        parse_scenario(scenario_text("guided") + 'command = ["x"]\n')


def test_a_relative_file_is_the_scenario_files_and_made_absolute_for_the_nodes(tmp_path):
    sub = tmp_path / "mine"
    sub.mkdir()
    (sub / "pd.py").write_text((EXAMPLES / "pd_controller.py").read_text())
    f = tmp_path / "s.toml"
    f.write_text(scenario_text("mine/pd.py:SlotPD"))
    sc, text = load_scenario(f)
    assert sc.ship(2).controller == f"{(sub / 'pd.py').resolve()}:SlotPD"
    assert parse_scenario(text) == sc  # what the nodes get runs the same plug-in


@pytest.mark.timeout(60)
def test_the_cli_refuses_a_plugin_that_does_not_load_with_the_scenario_exit_code(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text(scenario_text("missing.py:F"))
    p = fleet("run", str(f), "--engine", "inprocess", "--out", str(tmp_path / "runs"), check=False, timeout=60)
    assert p.returncode == exitcodes.BAD_INPUT, p
    (line,) = p.stderr.strip().splitlines()
    assert "ship 2's controller plug-in" in line and "missing.py:F' does not load: no such file" in line
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())


# -- end to end ---------------------------------------------------------------------------------------
def recorded(mcap: Path, run: str, ship: int, kind: str) -> list:
    """Ship `ship`'s messages of one kind as the file holds them, read with the mcap library."""
    from mcap.reader import make_reader

    out = []
    with open(mcap, "rb") as f:
        for _schema, _channel, message in make_reader(f).iter_messages(topics=[f"ship/{ship}/{kind}"]):
            out.append(m.decode(kind, message.data))
    if not out:  # topics are relative to the run in new files, whole keys in old ones
        raise AssertionError(f"no ship/{ship}/{kind} in {mcap}")
    return sorted(out, key=lambda x: x.step)


def expected_pd(text: str, ship: int, states: list[m.ShipState]) -> tuple[list[tuple], list[dict]]:
    """What a fresh SlotPD answers to these states, in order, and its telemetry after each."""
    sc = parse_scenario(text)
    law = SlotPD(ship, msgspec.to_builtins(sc))
    taus, tel = [], []
    for st in states:
        taus.append(tuple(law.answer(st.step, st.t, list(st.eta), list(st.nu))))
        tel.append(law.telemetry())
    return taus, tel


@pytest.mark.timeout(300)
def test_a_plugin_runs_in_both_engines_alike_its_commands_and_telemetry_recorded_and_replayed(tmp_path):
    """Under strategic path following (the law run alongside feeds the leader): the distributed
    lockstep run gives the in-process engine's bytes, and every command is the plug-in's answer."""
    from logging_tools.mcap_io import raw_messages

    f = tmp_path / "plug.toml"
    f.write_text(scenario_text(PD, duration=1.0) + '[formation]\nstrategy = "path_following"\n')
    raws = {}
    for engine in ("distributed", "inprocess"):
        out = tmp_path / engine
        fleet("run", str(f), "--engine", engine, "--out", str(out), "--quiet", timeout=200)
        d = run_dir(out)
        run = d.name
        sts = recorded(d / "run.mcap", run, 2, "state")
        cmds = recorded(d / "run.mcap", run, 2, "cmd")
        guid = recorded(d / "run.mcap", run, 2, "guidance")
        assert [c.step for c in cmds] == [s.step for s in sts] == list(range(101))
        taus, tel = expected_pd(f.read_text(), 2, sts)
        assert [c.tau for c in cmds] == taus  # every command the plug-in's answer to the recorded state
        assert [g.telemetry for g in guid] == tel and [g.tau for g in guid] == taus
        assert all(c.tau[1] != 0.0 for c in cmds[:5])  # (a law that sways: the shape is not trivially [X, 0, N])
        s = summary(d)
        assert s["completed"] and by_ship(s["ships"])[2]["controller"] == str(PD)
        assert "controller_failures" not in s
        raws[engine] = {k.replace(run, "<run>"): v for k, v in raw_messages(d / "run.mcap").items()
                        if k.rsplit("/", 1)[-1] in ("state", "cmd", "guidance", "feedback", "leader")}
    assert len(raws["inprocess"]) == 9 and raws["distributed"] == raws["inprocess"]
    # the replay draws its telemetry, and not the internals of the law run alongside
    from rrd_read import read_component

    fleet("replay", str(d / "run.mcap"), timeout=200)
    for name in ("e_u", "e_v"):
        steps, v = read_component(d / "run.rrd", f"/plugin/{name}/ship2", "Scalars:scalars")
        assert steps.tolist() == list(range(101)) and v[:, 0].tolist() == [x[name] for x in tel]
    for entity, drawn in (("/disturbance/x/ship1", True), ("/disturbance/x/ship2", False),
                          ("/errors/z_psi/ship2", False), ("/errors/along_cross/ship2", True)):
        assert (len(read_component(d / "run.rrd", entity, "Scalars:scalars")[0]) == 101) == drawn, entity


@pytest.mark.timeout(240)
def test_a_plugin_failing_mid_run_stops_its_vessel_and_the_run_goes_on_distributed(tmp_path, bad_plugins):
    f = tmp_path / "bad.toml"
    spec = f"{bad_plugins}:Raises"
    f.write_text(scenario_text(spec, duration=0.6))
    out = tmp_path / "runs"
    p = fleet("run", str(f), "--out", str(out), "--quiet", check=False, timeout=200)
    assert p.returncode == exitcodes.PLUGIN_FAILED, p
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, p.stderr
    assert f"error: ship 2's controller plug-in {spec!r} raised in answer at step {FAIL_AT}: ZeroDivisionError" \
        in lines[0] and "the run goes on without it" in lines[0]
    _the_run_went_on_without_ship_2(run_dir(out))


@pytest.mark.timeout(240)
def test_a_plugin_failing_mid_run_stops_its_vessel_and_the_run_goes_on_inprocess(tmp_path, bad_plugins):
    f = tmp_path / "bad.toml"
    spec = f"{bad_plugins}:NaN"
    f.write_text(scenario_text(spec, duration=0.6))
    out = tmp_path / "runs"
    p = fleet("run", str(f), "--engine", "inprocess", "--out", str(out), "--quiet", check=False, timeout=200)
    assert p.returncode == exitcodes.PLUGIN_FAILED, p
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and f"ship 2's controller plug-in {spec!r} answered step {FAIL_AT} with a non-finite" \
        in lines[0], p.stderr
    _the_run_went_on_without_ship_2(run_dir(out))


def _the_run_went_on_without_ship_2(d: Path) -> None:
    run = d.name
    cmds2 = recorded(d / "run.mcap", run, 2, "cmd")
    assert [c.step for c in cmds2] == list(range(FAIL_AT))
    assert [c.step for c in recorded(d / "run.mcap", run, 1, "cmd")] == list(range(61))  # ship 1 to the end
    sts2 = recorded(d / "run.mcap", run, 2, "state")
    assert sts2[-1].step == 60  # the plant integrates ship 2 on, with zero thrust (lost_command "zero")
    assert all(s.tau_applied == (0.0, 0.0, 0.0) for s in sts2 if s.step > FAIL_AT + 1)
    s = summary(d)
    assert s["completed"] and s["file_holds_every_step"]
    (fail,) = s["controller_failures"]
    assert (fail["ship"], fail["step"]) == (2, FAIL_AT) and math.isclose(fail["t"], FAIL_AT * 0.01)
    row = by_ship(s["ships"])[2]
    assert row["status"] == "lost" and f"its controller failed at {FAIL_AT * 0.01:.2f} s" in row["status_detail"]


@pytest.mark.timeout(240)
def test_a_foreign_controller_completes_an_authenticated_run_with_zenoh_and_json_alone(tmp_path):
    src = (EXAMPLES / "foreign_controller.py").read_text()
    assert "fleet" not in {ln.split()[1].split(".")[0] for ln in src.splitlines()
                           if ln.startswith(("import ", "from "))}  # no fleetsim import
    f = tmp_path / "ext.toml"
    text = scenario_text("external", duration=1.0) + \
        f"command = {json.dumps([sys.executable, str(EXAMPLES / 'foreign_controller.py')])}\n"
    f.write_text(text)
    out = tmp_path / "runs"
    p = fleet("run", str(f), "--out", str(out), "--quiet", timeout=200)  # authenticated: the default
    d = run_dir(out)
    run = d.name
    log = (d / "logs" / "vessel-2.log").read_text()
    assert f"foreign controller: ship 2 of run {run}" in log, log
    assert not (d / ".auth").exists()  # its credentials were the run's, gone with it
    sts = recorded(d / "run.mcap", run, 2, "state")
    cmds = recorded(d / "run.mcap", run, 2, "cmd")
    assert [c.step for c in cmds] == [s.step for s in sts] == list(range(101))
    taus, _ = expected_pd(text, 2, sts)
    assert [c.tau for c in cmds] == taus
    s = summary(d)
    assert s["completed"] and by_ship(s["ships"])[2]["status"] == "ok" and p.returncode == 0
    assert by_ship(s["ships"])[2]["controller"] == "external"


def test_an_external_controller_is_refused_by_the_inprocess_engine(tmp_path):
    f = tmp_path / "ext.toml"
    f.write_text(scenario_text("external"))
    p = fleet("run", str(f), "--engine", "inprocess", "--out", str(tmp_path / "runs"), check=False, timeout=60)
    assert p.returncode == exitcodes.USAGE and "have an external controller" in p.stderr, p


def test_the_documented_example_is_the_shipped_one():
    """docs/plugins.md's complete example is examples/pd_controller.py's code, line for line."""
    import re

    page = (ROOT / "docs" / "plugins.md").read_text()
    block = re.search(r"```python\n(.*?)```", page, re.S).group(1)
    shipped = {ln.split("#")[0].rstrip() for ln in (EXAMPLES / "pd_controller.py").read_text().splitlines()}
    missing = [ln for ln in block.splitlines() if ln.split("#")[0].rstrip() not in shipped
               and not ln.lstrip().startswith("#") and ln.strip()]
    assert not missing, missing
    assert "class SlotPD:" in block
    assert "    def answer(self, step: int, t: float, eta: list[float], nu: list[float])" in block


@pytest.mark.timeout(240)
def test_an_external_controller_without_a_command_is_started_by_hand_from_the_line_the_launcher_prints(tmp_path):
    import os
    import re
    import subprocess

    f = tmp_path / "ext.toml"
    text = scenario_text("external", duration=0.5)
    f.write_text(text)
    out = tmp_path / "runs"
    run = subprocess.Popen([sys.executable, "-m", "launch.cli", "run", str(f), "--out", str(out), "--quiet"],
                           cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    foreign = None
    try:
        for line in run.stderr:  # the launcher's lines before the run starts
            if line.startswith("ship 2 is external: start its controller with "):
                break
        else:
            raise AssertionError(f"no line saying how to start ship 2's controller; exit {run.wait()}")
        env = dict(re.findall(r"(FLEET_[A-Z]+)=(\S+)", line))
        assert set(env) == {"FLEET_HUB", "FLEET_RUN", "FLEET_SHIP", "FLEET_CREDENTIALS"} and env["FLEET_SHIP"] == "2"
        assert json.loads(Path(env["FLEET_CREDENTIALS"]).read_text())["user"] == "vessel-2"  # its own ship's user
        foreign = subprocess.Popen([sys.executable, str(EXAMPLES / "foreign_controller.py")],
                                   env={**os.environ, **env}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        _, err = run.communicate(timeout=200)
        assert run.returncode == 0, err
        assert foreign.wait(30) == 0  # it left by itself at the run's end
    finally:
        for p in (run, foreign):
            if p is not None and p.poll() is None:
                p.kill()
    d = run_dir(out)
    sts, cmds = recorded(d / "run.mcap", d.name, 2, "state"), recorded(d / "run.mcap", d.name, 2, "cmd")
    assert [c.tau for c in cmds] == expected_pd(text, 2, sts)[0] and len(cmds) == 51
    assert summary(d)["completed"]


@pytest.mark.timeout(120)
def test_a_plugins_vessel_takes_the_process_faults_a_restart_makes_it_anew(tmp_path):
    """Killed at 0.2 s and restarted at 0.3 s (in-process: the machine's process): no commands in
    between, a second factory call at the restart, and every command the plug-in's answer."""
    from launch.inprocess import run_inprocess

    f = tmp_path / "counted.py"
    f.write_text(f"import sys\nsys.path.insert(0, {str(EXAMPLES)!r})\nfrom pd_controller import SlotPD\n"
                 "MADE = []\n\ndef Counted(ship, sc):\n    MADE.append(ship)\n    return SlotPD(ship, sc)\n")
    text = scenario_text(f"{f}:Counted", duration=0.5) + \
        '[[faults]]\nkind = "kill"\nship = 2\nt = 0.2\n[[faults]]\nkind = "restart"\nship = 2\nt = 0.3\n'
    sc = parse_scenario(text)
    sent: dict[str, list[bytes]] = {}
    run_inprocess(sc, "r", lambda k, b, ns: sent.setdefault(k, []).append(b), progress=False)
    cmds = [m.decode("cmd", b) for b in sent["fleet/r/ship/2/cmd"]]
    sts = {s.step: s for s in (m.decode("state", b) for b in sent["fleet/r/ship/2/state"])}
    assert [c.step for c in cmds] == list(range(20)) + list(range(30, 51))
    law = SlotPD(2, msgspec.to_builtins(sc))
    assert [c.tau for c in cmds] == [tuple(law.answer(c.step, sts[c.step].t, list(sts[c.step].eta),
                                                      list(sts[c.step].nu))) for c in cmds]
    made = next(mod for name, mod in sys.modules.items() if name.startswith("fleet_plugin_")
                and getattr(mod, "__file__", "") == str(f)).MADE
    assert made == [2, 2]


def test_a_forged_guidance_telemetry_reads_back_bounded_and_well_named():
    """From a member with valid credentials: more names than a plug-in may give, and names that would
    place a series elsewhere in the replay, are not read (the first 32 well-formed names are)."""
    from logging_tools.mcap_io import guidance_arrays

    tel = {"../map": 1.0, **{f"n{i}": float(i) for i in range(40)}, "a/b": 2.0}
    g = m.Guidance(m.SCHEMA_VERSION, 2, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                   0.0, 0.0, 0.0, 0.0, (0.0, 0.0, 0.0), telemetry=tel)
    plain = msgspec.structs.replace(g, telemetry=None)
    gd = guidance_arrays([m.decode("guidance", m.encode(g)), plain])
    names = [k for k in gd if k.startswith("telemetry.")]
    assert names == [f"telemetry.n{i}" for i in range(32)]
    assert gd["telemetry.n5"][0] == 5.0 and math.isnan(gd["telemetry.n5"][1])
