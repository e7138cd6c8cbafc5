"""The formation strategy as scenario data: every new field validated with an error naming it."""

import re

import pytest
from conftest import ROOT

from fleet.scenario import ScenarioError
from fleet.scenario_toml import parse_scenario, scenario_toml

PAPER = (ROOT / "scenarios" / "paper.toml").read_text()


def with_block(block: str) -> str:
    return PAPER + "\n" + block


BAD = {
    "unknown strategy": ('[formation]\nstrategy = "swarm"\n',
                         r"Invalid enum value 'swarm' - at `\$\.formation\.strategy`"),
    "kappa one": ("[formation]\nkappa = 1.0\n", r"\$\.formation\.kappa: must be in \[0, 1\)"),
    "kappa negative": ("[formation]\nkappa = -0.1\n", r"\$\.formation\.kappa: must be in \[0, 1\)"),
    "kappa nan": ("[formation]\nkappa = nan\n", r"\$\.formation\.kappa: must be a finite number"),
    "kappa a string": ('[formation]\nkappa = "much"\n', r"Expected `float`, got `str` - at `\$\.formation\.kappa`"),
    "lag_scale zero": ("[formation]\nlag_scale = 0.0\n", r"\$\.formation\.lag_scale: must be > 0"),
    "lag_scale negative": ("[formation]\nlag_scale = -2.0\n", r"\$\.formation\.lag_scale: must be > 0"),
    "speed_rate zero": ("[formation]\nspeed_rate = 0.0\n", r"\$\.formation\.speed_rate: must be > 0"),
    "speed_rate too fast for dt": ("[formation]\nspeed_rate = 200.0\n",
                                   r"\$\.formation\.speed_rate: speed_rate \* dt must be <= 1"),
    "unknown formation field": ("[formation]\nkapa = 0.5\n", r"unknown field `kapa`"),
    "range zero": ("[comms]\nrange = 0.0\n", r"\$\.comms\.range: must be > 0"),
    "range negative": ("[comms]\nrange = -5.0\n", r"\$\.comms\.range: must be > 0"),
}


@pytest.mark.timeout(30)
@pytest.mark.parametrize("case", BAD)
def test_bad_strategy_field_gets_its_specific_error(case):
    block, pattern = BAD[case]
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(with_block(block), "bad.toml")
    assert re.search(pattern, str(exc.value)), str(exc.value)
    assert str(exc.value).startswith("bad.toml")


@pytest.mark.timeout(30)
def test_bad_anti_windup_names_the_field():
    text = PAPER.replace("sigma = 0.9", 'sigma = 0.9\nanti_windup = "sometimes"', 1)
    with pytest.raises(ScenarioError, match=r"Invalid enum value 'sometimes' - at `\$\.gains\.anti_windup`"):
        parse_scenario(text, "bad.toml")


@pytest.mark.timeout(30)
def test_defaults_are_the_paper_case_and_round_trip():
    sc = parse_scenario(PAPER)
    assert sc.formation.strategy == "trajectory_tracking" and not sc.path_following
    assert (sc.formation.kappa, sc.formation.lag_scale, sc.formation.speed_rate) == (0.8, 1.0, 0.5)
    assert sc.gains.anti_windup == "none" and sc.comms.range is None
    pf = parse_scenario(with_block('[formation]\nstrategy = "path_following"\nkappa = 0.5\n[comms]\nrange = 40.0\n'))
    assert pf.path_following and pf.formation.kappa == 0.5 and pf.comms.range == 40.0
    for s in (sc, pf):
        assert parse_scenario(scenario_toml(s)) == s
