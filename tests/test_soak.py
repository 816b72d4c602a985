"""Issue 5, point 3: numerical health over a long closed loop (60 s here; an hour by hand)."""

import json

import pytest

from hrftc_gen.studies.calibrate import load_threshold
from hrftc_gen.cli import main
from hrftc_gen.studies.soak import SoakPlan, soak, soak_scenario


def test_soak_scenario_has_every_kind_of_event():
    scenario = soak_scenario(600.0, 1)
    assert len(scenario.faults) >= 5 and len(scenario.noise) >= 3
    assert {e.kind for e in scenario.sensors} == {"spike", "stuck", "dropout"}
    assert {e.channel for e in scenario.sensors} == set(range(1, 7))
    assert min(f.time for f in scenario.faults) >= 3.0
    assert any(f.loss == 0.0 for f in scenario.faults)  # repairs, too
    assert soak_scenario(600.0, 1) == scenario and soak_scenario(600.0, 2) != scenario


@pytest.mark.parametrize("seed", [3])
def test_sixty_second_soak_stays_healthy(c_engine, default_config, seed):
    report = soak(c_engine, default_config, 60.0, seed, threshold=load_threshold())
    assert report["steps"] == 60001 and report["nonfinite_samples"] == 0
    assert report["events"]["faults"] >= 1 and report["events"]["sensor_glitches"] >= 5
    assert report["P"]["positive_definite"] and report["P"]["max_relative_asymmetry"] <= 1e-12
    guards = report["guards"]
    assert set(guards) == {"cholesky_P", "cholesky_Pyy", "gated", "not_delivered"}
    assert sum(guards["not_delivered"]) > 0  # the glitches were seen, and said so
    assert report["loss_error_after_settling"]["max"] <= 0.02
    assert report["tracking_error"]["max"] <= 0.5
    assert report["alarm_samples_on_healthy_actuators"] == 0


def test_soak_cli_writes_its_report(tmp_path, capsys):
    out = tmp_path / "soak.json"
    assert main(["soak", "--duration", "2", "--seed", "4", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "soak 2 s (seed 4, hrftc with ajukf, noise up to 1e-05): 2001 steps" in text
    report = json.loads(out.read_text())
    assert report["steps"] == 2001 and report["nonfinite_samples"] == 0
    assert [p.name for p in tmp_path.iterdir()] == ["soak.json"]


def test_soak_without_velocity_spikes_moves_them_to_the_angles():
    every = soak_scenario(600.0, 1)
    angles_only = soak_scenario(600.0, 1, SoakPlan(velocity_spikes=False))
    assert len(every.sensors) == len(angles_only.sensors)
    assert any(e.kind == "spike" and e.channel > 3 for e in every.sensors)
    assert all(e.channel <= 3 for e in angles_only.sensors if e.kind == "spike")
    assert [e.time for e in every.sensors] == [e.time for e in angles_only.sensors]
