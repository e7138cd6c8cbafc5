"""A mistyped scenario says what would have been right: an unknown value lists the valid ones and the
nearest, an unknown field the nearest name, and every error gives the line of the file it is on."""

import re
import subprocess

import pytest
from conftest import ROOT

from fleet.scenario import ScenarioError
from fleet.scenario_toml import parse_scenario

PAPER = (ROOT / "scenarios" / "paper.toml").read_text()
FAULT_KINDS = ["kill", "restart", "freeze", "command_loss", "command_delay", "thrust_limit", "disturbance",
               "recorder_kill", "leader_loss", "leader_delay", "feedback_loss", "feedback_delay", "measurement_dropout"]


def error_of(text: str) -> str:
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(text, "s.toml")
    msg = str(exc.value)
    assert "\n" not in msg
    return msg


def line_no(text: str, needle: str) -> int:
    """The 1-based line of the one line holding `needle` (found here by plain search, not by the code)."""
    (n,) = [i for i, line in enumerate(text.splitlines(), 1) if needle in line]
    return n


def with_fault(body: str) -> str:
    return PAPER + "\n[[faults]]\n" + body + "\n"


def test_an_unknown_fault_kind_lists_every_kind_and_the_nearest():
    text = with_fault('kind = "frezee"\nship = 1\nt = 5.0\nduration = 1.0')
    msg = error_of(text)
    assert msg.startswith(f"s.toml:{line_no(text, 'frezee')}: Invalid value 'frezee' - at `$.faults[0].kind`")
    listed = re.search(r"valid: ([a-z_, ]+);", msg).group(1).split(", ")
    assert sorted(listed) == sorted(FAULT_KINDS)
    assert msg.endswith("did you mean 'freeze'?")


@pytest.mark.parametrize("field,old,new,valid,nearest", [
    ("timing.mode", 'mode = "lockstep"', 'mode = "lockstepp"', ["lockstep", "realtime"], "lockstep"),
    ("path.kind", 'kind = "sinusoid"', 'kind = "sinusiod"', ["line", "sinusoid", "circle", "waypoints"], "sinusoid"),
    ("lost_command", 'lost_command = "zero"', 'lost_command = "Hold"', ["zero", "hold"], "hold"),
])
def test_an_unknown_enum_value_lists_the_valid_ones_and_the_nearest(field, old, new, valid, nearest):
    text = PAPER.replace(old, new, 1)
    msg = error_of(text)
    assert msg.startswith(f"s.toml:{line_no(text, new)}: ")
    assert f"at `$.{field}`; valid: {', '.join(valid)}; did you mean {nearest!r}?" in msg


def test_an_unknown_value_far_from_every_valid_one_lists_them_without_a_guess():
    msg = error_of(PAPER.replace('mode = "lockstep"', 'mode = "xyzzy"', 1))
    assert msg.endswith("valid: lockstep, realtime") and "did you mean" not in msg


@pytest.mark.parametrize("body,typo,meant", [
    ('kind = "command_delay"\nship = 1\nt = 5.0\nduration = 1.0\ndelay = 100.0', "delay", "delay_ms"),
    ('kind = "freeze"\nshp = 1\nt = 5.0\nduration = 1.0', "shp", "ship"),
    ('kind = "command_loss"\nship = 1\nt = 5.0\nduration = 1.0\nprobabilty = 0.5', "probabilty", "probability"),
])
def test_an_unknown_fault_field_suggests_the_nearest_of_that_kind(body, typo, meant):
    text = with_fault(body)
    msg = error_of(text)
    assert msg.startswith(f"s.toml:{line_no(text, typo + ' =')}: Object contains unknown field `{typo}`")
    assert msg.endswith(f"did you mean `{meant}`?")


def test_an_unknown_table_field_suggests_the_nearest():
    text = PAPER.replace("sigma = 0.9", "sigma = 0.9\ndelta_omgea = 1.0", 1)
    msg = error_of(text)
    assert msg.startswith(f"s.toml:{line_no(text, 'delta_omgea')}: ")
    assert msg.endswith("did you mean `delta_omega`?")


def test_an_unknown_top_level_field_or_table_suggests_the_nearest():
    text = PAPER.replace('name = "paper"', 'nmae = "paper"', 1)
    assert error_of(text) == (f"s.toml:{line_no(text, 'nmae')}: Object contains unknown field `nmae`; "
                              "did you mean `name`?")
    text = PAPER.replace("[timing]", "[timming]", 1)
    assert error_of(text) == (f"s.toml:{line_no(text, 'timming')}: Object contains unknown field `timming`; "
                              "did you mean `timing`?")


def test_an_unknown_name_near_nothing_lists_the_fields_there():
    msg = error_of(PAPER.replace("speed = 0.25", "speed = 0.25\nzzz = 1.0", 1))
    assert msg.endswith("(fields here: speed, varpi0)")


@pytest.mark.parametrize("old,new,field", [
    ("sigma = 0.9", "sigma = 1.5", "$.gains.sigma: must be in (0, 1], got 1.5"),
    ("speed = 0.25", "speed = -0.25", "$.leader.speed: must be > 0, got -0.25"),
    ("eta0 = [-7.0, -1.0, 1.3]", "eta0 = [-7.0, -1.0, 1.3]\nthrust_limit = [1.0, 0.0, 1.0]",
     "$.ships[2].thrust_limit: every axis limit must be > 0"),
])
def test_a_broken_rule_names_the_line_of_its_field(old, new, field):
    text = PAPER.replace(old, new, 1)
    needle = new.splitlines()[-1]
    assert error_of(text) == f"s.toml:{line_no(text, needle)}: {field}"


def test_the_line_is_found_past_multi_line_arrays_and_in_the_right_array_table():
    text = PAPER.split("[path]")[0] + ('[path]\nkind = "waypoints"\nwaypoints = [\n  [0.0, 0.0],\n  [10.0, 10.0],\n'
                                       '  [10.0, 25.0],\n]\n\n[leader]' + PAPER.split("[leader]")[1])
    text += ('\n[[faults]]\nkind = "kill"\nship = 1\nt = 5.0\n\n[[faults]]\nkind = "command_delay"\nship = 2\n'
             't = 6.0\nduration = 1.0\ndelay_ms = -5.0\n')
    assert error_of(text) == (f"s.toml:{line_no(text, 'delay_ms = -5.0')}: $.faults[1].delay_ms: must be > 0, "
                              "got -5.0")


def test_fleet_run_says_it_in_one_line_and_exits_4(tmp_path):
    from test_cli import FLEET, bare_env

    from launch import exitcodes

    f = tmp_path / "bad.toml"
    f.write_text(with_fault('kind = "kil"\nship = 1\nt = 5.0'))
    p = subprocess.run([FLEET, "run", str(f), "--out", str(tmp_path / "runs")], capture_output=True, text=True,
                       env=bare_env(), timeout=120)
    assert p.returncode == exitcodes.BAD_INPUT
    assert p.stderr.count("\n") == 1 and p.stderr.startswith(f"error: {f}:{line_no(f.read_text(), 'kil')}: ")
    assert "did you mean 'kill'?" in p.stderr
    assert not (tmp_path / "runs").exists()
