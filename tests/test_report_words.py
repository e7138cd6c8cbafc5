"""The printed report says what it means: being in formation and being a member are two columns, no
section is printed empty, a lockstep run's losses are not called stale commands, and a realtime run
that could not keep real time says so first (and in summary.json), with what to do."""

from __future__ import annotations

import json

import pytest
from fleetrun import fleet, run_dir, undocumented_report_fields

from logging_tools.report import BEHIND_SHARE, format_report, lockstep_timing


def row(ship, status="ok", detail="", time_to_slot=12.5, final=0.01, saturated=False):
    return {"ship": ship, "status": status, "status_detail": detail, "time_to_slot_s": time_to_slot,
            "final_formation_error_m": final, "max_formation_error_m": 3.0,
            "max_abs_tau": {"X": 1.0, "Y": 2.0, "N": 3.0}, "max_abs_tau_commanded": {"X": 1.0, "Y": 2.0, "N": 3.0},
            "thrust_saturated": saturated}


def columns(text: str) -> tuple[str, list[str]]:
    """The table's header line and its rows."""
    lines = text.splitlines()
    i = next(k for k, ln in enumerate(lines) if ln.lstrip().startswith("ship "))
    head = lines[i]
    rows = []
    for ln in lines[i + 2:]:
        if not ln[:4].strip().isdigit():
            break
        rows.append(ln)
    return head, rows


def test_in_formation_and_membership_are_two_columns_that_do_not_contradict():
    s = {"run": "r", "scenario": "paper", "engine": "distributed", "mode": "lockstep", "steps": 1000,
         "ships": [row(1), row(2, time_to_slot=None, final=2.5),
                   row(3, "rejoined", "lost at 5.00 s, rejoined at 9.00 s", saturated=True),
                   row(4, "no_data", "no states recorded", None, None)]}
    text = format_report(s)
    head, rows = columns(text)
    assert "in formation (0.1 m)" in head and "membership" in head and "status" not in head
    r1, r2, r3, r4 = rows
    assert "from 12.50 s" in r1 and r1.endswith("member throughout")
    # a ship not in its slot at the end is "not by the end", and still a member throughout: no "ok" beside "never"
    assert "not by the end" in r2 and "member throughout" in r2 and " ok" not in r2 and "never" not in r2
    assert "lost at 5.00 s, rejoined at 9.00 s" in r3 and r3.rstrip().endswith("thrust saturated")
    assert "notes" in head  # the saturation is a note of its own, not part of the membership
    assert "no states recorded" in r4 and "from " not in r4


def test_a_run_without_faults_prints_no_empty_faults_section():
    base = {"run": "r", "scenario": "paper", "engine": "distributed", "mode": "lockstep", "steps": 100,
            "ships": [row(1)]}
    empty = {**base, "fault_report": {"ships": [], "unfaulted": [], "fleet_wide": []}}  # a loss, no fault
    assert not [ln for ln in format_report(empty).splitlines() if ln.startswith("faults")]
    sea = {**base, "fault_report": {"ships": [], "unfaulted": [], "fleet_wide": [{"kind": "disturbance", "t": 50.0}]}}
    (line,) = [ln for ln in format_report(sea).splitlines() if ln.startswith("faults")]
    assert line == "faults: disturbance at 50 s (fleet-wide)"
    for text in (format_report(empty), format_report(sea), format_report(base)):
        assert all(not ln.rstrip().endswith(":") for ln in text.splitlines()), text


def test_a_lockstep_run_s_lost_member_is_not_called_stale():
    lost_only = {"steps_measured": 3000, "stale_commands": 0, "steps_with_a_member_lost": 3000,
                 "steps_with_a_stale_command": 0}
    assert lockstep_timing(lost_only) == "a member lost for 3000 steps; no stale commands"
    both = {"steps_measured": 40, "stale_commands": 7, "steps_with_a_member_lost": 33,
            "steps_with_a_stale_command": 7}
    assert lockstep_timing(both) == ("a member lost for 33 steps; 7 stale commands (the plant held a ship's last "
                                     "one) in 7 steps")
    stale_only = {"steps_measured": 5, "stale_commands": 5, "steps_with_a_member_lost": 0,
                  "steps_with_a_stale_command": 5}
    assert lockstep_timing(stale_only) == "5 stale commands (the plant held a ship's last one) in 5 steps"


@pytest.mark.timeout(300)
def test_a_realtime_run_that_falls_behind_says_so_first_and_in_summary_json(tmp_path):
    """At 40 times real time a 100 Hz plant has 0.25 ms a step, far less than a round trip through
    the hub: the run cannot keep up on any machine (nearly every step late)."""
    p = fleet("run", "--mode", "realtime", "--speed", "40", "--duration", "5", "--out", str(tmp_path), "--quiet",
              timeout=240)
    d = run_dir(tmp_path)
    s = json.loads((d / "summary.json").read_text())
    assert s["timing"]["late_share"] > BEHIND_SHARE  # the premise: it fell behind
    assert s["realtime_kept_up"] is False
    w = s["realtime_warning"]
    assert w.startswith("WARNING: this realtime run fell behind real time")
    assert f"{100 * s['timing']['late_share']:.1f} % of steps late" in w
    assert "--speed 20" in w and "--vessels-per-process 3" in w and "--mode lockstep" in w
    assert p.stdout.splitlines()[0] == w  # the report's first line
    assert fleet("report", str(d / "run.mcap")).stdout.splitlines()[0] == w
    assert not undocumented_report_fields(s)


def test_a_realtime_run_that_kept_up_has_no_warning():
    from logging_tools.report import behind_warning

    s = {"run": "r", "scenario": "paper", "engine": "distributed", "mode": "realtime", "steps": 100,
         "ships": [row(1)], "realtime_kept_up": True, "realtime_warning": None,
         "timing": {"steps_measured": 101, "late_steps": 0, "late_share": 0.0, "stale_commands": 0,
                    "stale_share": 0.0, "late_answers": 0}}
    assert format_report(s).startswith("run r ")
    assert "--vessels-per-process" not in behind_warning(0.5, 0.5, 1.0, 1)  # one ship: one process already


def test_a_member_fault_is_listed_under_faults():
    r3 = {"ship": 3, "faults": [{"kind": "kill", "t": 10.0}, {"kind": "restart", "t": 20.0}],
          "lost_at": [10.0], "rejoined_at": [20.0], "stale_steps": 0, "noticed": [],
          "error_before_m": 0.01, "error_during_max_m": 2.5, "error_final_m": 0.02, "back_in_slot_after_s": 41.0}
    s = {"run": "r", "scenario": "paper", "engine": "distributed", "mode": "lockstep", "steps": 100,
         "ships": [row(3, "rejoined", "lost at 10.00 s, rejoined at 20.00 s")],
         "fault_report": {"ships": [r3], "unfaulted": [], "fleet_wide": []}}
    lines = format_report(s).splitlines()
    i = lines.index("faults:")
    assert lines[i + 1].startswith("  ship 3: kill at 10 s, restart at 20 s; lost at 10.00 s; rejoined at 20.00 s")
