"""The scenario's words for the sea and the sensors: every bad value names its field and rule, a good
sea and good sensors load, the tables read back from their TOML, and a scenario without them is what
it was."""

import math

import msgspec
import pytest
from conftest import ROOT

from fleet import sea, sea_spec
from fleet.faults import MeasurementDropoutFault
from fleet.scenario import Scenario, ScenarioError
from fleet.scenario_toml import parse_scenario, scenario_toml

pytestmark = pytest.mark.timeout(60)

PAPER = (ROOT / "scenarios" / "paper.toml").read_text()

BAD = {
    "negative current sigma": ("[sea.current]\nspeed = 0.1\nsigma = -0.01", r"\$\.sea\.current\.sigma: must be >= 0"),
    "mu zero": ("[sea.current]\nmu = 0.0", r"\$\.sea\.current\.mu: must be in \(0, 1/dt = 100\]"),
    "mu beyond a step": ("[sea.current]\nmu = 250.0", r"\$\.sea\.current\.mu: must be in \(0, 1/dt"),
    "direction mu out of range": ("[sea.current]\ndirection_mu = -1.0", r"\$\.sea\.current\.direction_mu"),
    "negative current speed": ("[sea.current]\nspeed = -0.1", r"\$\.sea\.current\.speed: must be >= 0"),
    "direction sigma beyond a half turn": ("[sea.current]\ndirection_sigma_deg = 75.0",
                                           r"\$\.sea\.current\.direction_sigma_deg: must be <= 60"),
    "misspelt current field": ("[sea.current]\nsped = 0.1", r"unknown field `sped` - at `\$\.sea\.current`"),
    "negative sea seed": ("[sea]\nseed = -3", r"\$\.sea\.seed: must be an integer in \[0, 2\*\*63\)"),
    "negative wind speed": ("[sea.wind]\nspeed = -2.0", r"\$\.sea\.wind\.speed: must be >= 0"),
    "negative gust sigma": ("[sea.wind]\ngust_sigma = -1.0", r"\$\.sea\.wind\.gust_sigma: must be >= 0"),
    "gust shorter than a step": ("[sea.wind]\ngust_tau = 0.0", r"\$\.sea\.wind\.gust_tau: must be >= timing\.dt"),
    "wave height without period": ("[sea.waves]\nheight = 0.05", r"\$\.sea\.waves\.period: a wave height needs a peak"),
    "wave period without height": ("[sea.waves]\nperiod = 1.2", r"\$\.sea\.waves\.height: \[sea\.waves\] needs"),
    "negative wave height": ("[sea.waves]\nheight = -0.05\nperiod = 1.2", r"\$\.sea\.waves\.height: must be > 0"),
    "wave period under ten steps": ("[sea.waves]\nheight = 0.05\nperiod = 0.05",
                                    r"\$\.sea\.waves\.period: must be >= 10 plant steps"),
    "jonswap gamma out of range": ("[sea.waves]\nheight = 0.05\nperiod = 1.2\ngamma = 0.5",
                                   r"\$\.sea\.waves\.gamma: must be in \[1, 7\]"),
    "nan wind": ("[sea.wind]\nspeed = nan", r"\$\.sea\.wind\.speed: must be a finite number"),
    "negative position sigma": ("[sensors]\nposition_sigma = -0.1", r"\$\.sensors\.position_sigma: must be >= 0"),
    "negative heading sigma": ("[sensors]\nheading_sigma = -0.1", r"\$\.sensors\.heading_sigma: must be >= 0"),
    "negative velocity sigma": ("[sensors]\nvelocity_sigma = -0.1", r"\$\.sensors\.velocity_sigma: must be >= 0"),
    "rate beyond the plant's": ("[sensors]\nrate_hz = 200.0", r"\$\.sensors\.rate_hz: must be in \(0, 1/dt = 100\]"),
    "rate not a whole number of steps": ("[sensors]\nrate_hz = 30.0",
                                         r"\$\.sensors\.rate_hz: must make a sample every whole number of plant"),
    "per-ship sigma negative": ("[sensors]\n\n[[sensors.ships]]\nid = 2\nvelocity_sigma = -0.2",
                                r"\$\.sensors\.ships\[0\]\.velocity_sigma: must be >= 0"),
    "per-ship sensors of no ship": ("[sensors]\n\n[[sensors.ships]]\nid = 7", r"\$\.sensors\.ships\[0\]\.id: no ship"),
    "per-ship sensors twice": ("[sensors]\n\n[[sensors.ships]]\nid = 1\n\n[[sensors.ships]]\nid = 1",
                               r"\$\.sensors\.ships\[1\]\.id: ship 1 is also sensors\.ships\[0\]"),
    "unknown between": ('[sensors]\nbetween = "guess"', r"Invalid enum value 'guess' - at `\$\.sensors\.between`"),
    "dropout without sensors": ("[[faults]]\nkind = \"measurement_dropout\"\nship = 1\nt = 5.0\nduration = 2.0",
                                r"\$\.faults\[0\]\.kind: measurement_dropout needs a \[sensors\] table"),
    "dropout of no ship": ("[sensors]\n\n[[faults]]\nkind = \"measurement_dropout\"\nship = 9\nt = 5.0\n"
                           "duration = 2.0", r"\$\.faults\[0\]\.ship: no ship with id 9"),
    "dropout of no length": ("[sensors]\n\n[[faults]]\nkind = \"measurement_dropout\"\nship = 1\nt = 5.0\n"
                             "duration = 0.0", r"\$\.faults\[0\]\.duration: must be > 0"),
    "dropout at the start": ("[sensors]\n\n[[faults]]\nkind = \"measurement_dropout\"\nship = 1\nt = 0.0\n"
                             "duration = 1.0", r"\$\.faults\[0\]\.t: a measurement dropout starts after step 0"),
}


@pytest.mark.parametrize("case", list(BAD), ids=list(BAD))
def test_bad_sea_and_sensor_values_name_the_field_and_the_rule(case):
    extra, pattern = BAD[case]
    with pytest.raises(ScenarioError, match=pattern) as err:
        parse_scenario(PAPER + "\n" + extra + "\n", "paper.toml")
    assert "\n" not in str(err.value)


GOOD = {
    "current": "[sea]\nseed = 4\n\n[sea.current]\nspeed = 0.05\ndirection_deg = 45.0\nmu = 0.02\nsigma = 0.01",
    "wind": "[sea.wind]\nspeed = 1.0\nfrom_deg = 30.0\ngust_sigma = 0.2\ngust_tau = 5.0",
    "waves": "[sea.waves]\nheight = 0.04\nperiod = 1.2\nfrom_deg = 200.0",
}


@pytest.mark.parametrize("case", list(GOOD), ids=list(GOOD))
def test_a_good_sea_loads_now_that_the_plant_applies_it(case):
    sc = parse_scenario(PAPER + "\n" + GOOD[case] + "\n", "paper.toml")
    assert sc.sea is not None and getattr(sc.sea, case) is not None


def test_good_sensors_and_a_dropout_load():
    """The sensors are wired into the vessels (fleet.vessel_machine): a good table and a dropout load."""
    text = PAPER + ('\n[sensors]\nseed = 2\nposition_sigma = 0.05\nheading_sigma = 0.01\nrate_hz = 20.0\n'
                    '\n[[faults]]\nkind = "measurement_dropout"\nship = 2\nt = 30.0\nduration = 5.0\n')
    sc = parse_scenario(text, "paper.toml")
    assert sc.sensors.rate_hz == 20.0 and isinstance(sc.faults[0], MeasurementDropoutFault)


def test_the_tables_read_back_from_their_toml_and_build_their_models():
    """What a run would record (scenario_toml) decodes to the same scenario, nested tables included."""
    base = parse_scenario(PAPER)
    sc = msgspec.structs.replace(
        base,
        sea=sea_spec.SeaSpec(seed=3, current=sea_spec.CurrentSpec(speed=0.1, direction_deg=90.0, mu=0.05, sigma=0.02,
                                                                  direction_sigma_deg=5.0, shear=0.001),
                             wind=sea_spec.WindSpec(speed=2.0, from_deg=10.0, gust_sigma=0.3, gust_tau=4.0),
                             waves=sea_spec.WaveSpec(height=0.04, period=1.2, from_deg=180.0)),
        sensors=sea_spec.SensorSpec(seed=1, position_sigma=0.02, rate_hz=10.0, between="dead_reckon",
                                    ships=[sea_spec.ShipSensorSpec(id=3, position_sigma=0.5, yaw_rate_sigma=0.01)]),
        faults=[MeasurementDropoutFault(ship=1, t=10.0, duration=2.0)])
    text = scenario_toml(sc)
    assert "[sea.current]" in text and "[sea.wind]" in text and "[sea.waves]" in text and "[sensors]" in text
    assert "[[sensors.ships]]" in text
    assert msgspec.toml.decode(text, type=Scenario) == sc
    c = sea_spec.current_model(sc.sea.current)
    assert c.direction == pytest.approx(math.pi / 2)
    assert c.speed_gm == sea.GaussMarkov(0.05, 0.02, 0.06)
    assert c.direction_gm.mu == 0.05 and c.direction_gm.sigma == pytest.approx(math.radians(5.0))
    assert sea_spec.gust_model(sc.sea.wind) == sea.GaussMarkov(0.25, 0.3, pytest.approx(0.9))
    assert sea_spec.wave_model(sc.sea.waves).omega0 == pytest.approx(2 * math.pi / 1.2)
    s = sea_spec.sensor_model(sc.sensors, sc.timing.dt, [1, 2, 3])
    assert s.every == 10 and s.dead_reckon
    assert s.position_sigma.tolist() == [0.02, 0.02, 0.5]  # ship 3 its own, the others the fleet's
    assert s.yaw_rate_sigma.tolist() == [0.0, 0.0, 0.01] and s.heading_sigma.tolist() == [0.0, 0.0, 0.0]


def test_without_sea_or_sensors_a_scenario_and_its_text_are_what_they_were():
    sc = parse_scenario(PAPER)
    assert sc.sea is None and sc.sensors is None
    text = scenario_toml(sc)
    assert "[sea" not in text and "[sensors" not in text
    assert parse_scenario(text) == sc
