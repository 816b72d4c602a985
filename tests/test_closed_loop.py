"""Issue 4's acceptance: HRFTC + AJUKF in closed loop on the paper's scenarios (C backend)."""

import json
from dataclasses import replace

import numpy as np
import pytest

from hrftc_gen.studies.calibrate import load_threshold
from hrftc_gen.cli import main
from hrftc_gen.run.scenario import load_scenario
from hrftc_gen.run.sim import run_closed_loop, simulate_closed_loop, trailing_rms


@pytest.fixture(scope="module")
def threshold():
    return load_threshold(None)


@pytest.fixture(scope="module")
def runs(c_engine, default_config, threshold):
    """summary per (scenario, law), plus each faulty scenario without its faults."""
    out = {}
    for name in ("paper-table2", "paper-table4"):
        scenario = load_scenario(name)
        for law, s in (("hrftc", scenario), ("hinf", scenario),
                       ("fault-free", replace(scenario, faults=()))):
            out[name, law] = run_closed_loop(c_engine, default_config, s,
                                             "hrftc" if law == "fault-free" else law, "ajukf",
                                             backend="c", threshold=threshold)
    return out


@pytest.mark.parametrize("name", ["paper-table2", "paper-table4"])
def test_detection_and_estimation_hold_in_closed_loop(runs, name):
    summary = runs[name, "hrftc"][3]
    for actuator in summary["actuators"]:
        assert not actuator["false_alarm"]
        assert actuator["detection_delay"] is not None and actuator["detection_delay"] <= 0.050
        assert abs(actuator["estimated_loss"] - actuator["fault_loss"]) <= 0.01
    assert summary["health"]["P_positive_definite"] and summary["health"]["finite"]


@pytest.mark.parametrize("name", ["paper-table2", "paper-table4"])
def test_hrftc_keeps_the_trajectory_and_hinf_alone_loses_it(runs, name):
    hrftc = runs[name, "hrftc"][3]["control"]["faults"]
    hinf = runs[name, "hinf"][3]["control"]["faults"]
    truth = runs[name, "fault-free"][0]
    error = truth.x[:, :3] - truth.theta_ref
    for ours, theirs in zip(hrftc, hinf):
        window = (truth.t >= ours["time"] - 1e-12) & (truth.t < ours["time"] + 1 - 1e-12)
        fault_free = np.sqrt(np.mean(error[window] ** 2))
        assert ours["tracking_rms_next_second"] <= 2 * fault_free
        assert theirs["tracking_rms_next_second"] >= 3 * ours["tracking_rms_next_second"]


def test_fault_free_run_never_leaves_hinf(c_engine, default_config, threshold):
    scenario = load_scenario("paper-unknown-noise")
    truth, estimates, log, summary = run_closed_loop(c_engine, default_config, scenario, "hrftc",
                                                     "ajukf", backend="c", threshold=threshold)
    assert np.all(log.phi1 == 1.0) and np.all(log.active_law == 0.0)
    assert summary["control"]["switch_to_ftc"] == []
    assert not log.alarm.any()
    assert summary["control"]["tracking_rms_after_warmup"] < 0.1


def test_symbolic_and_c_closed_loops_agree(c_engine, symbolic_engine, default_config, threshold):
    scenario = load_scenario("paper-table2")
    c_run = simulate_closed_loop(c_engine, default_config, scenario, "hrftc", "ajukf", threshold)
    s_run = simulate_closed_loop(symbolic_engine, default_config, scenario, "hrftc", "ajukf",
                                 threshold)
    assert len(c_run[0].t) == 10001
    for a, b in ((c_run[0].x, s_run[0].x), (c_run[0].tau, s_run[0].tau),
                 (c_run[1].x_hat, s_run[1].x_hat), (c_run[1].P, s_run[1].P),
                 (c_run[2].phi1, s_run[2].phi1)):
        assert np.max(np.abs(a - b)) <= 1e-9


def test_trailing_rms_and_recovery_are_what_they_say():
    values = np.array([3.0, 4.0, 0.0, 0.0])
    assert np.allclose(trailing_rms(values, 2), [3.0, 5 / np.sqrt(2), 4 / np.sqrt(2), 0.0])


def test_simulate_cli_closed_loop(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["simulate", "--scenario", "paper-table4", "--controller", "ntsm-ftc",
                 "--estimator", "jukf", "--no-plots", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["controller"] == "ntsm-ftc" and summary["estimator"] == "jukf"
    assert len(summary["control"]["faults"]) == 3
    header = (out / "trajectory.csv").read_text().splitlines()[0].split(",")
    assert "phi1" in header and "tau3" in header
    assert "recovered in" in capsys.readouterr().out


def test_closed_loop_needs_an_estimator_of_the_losses(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["simulate", "--scenario", "paper-table2", "--controller", "hrftc",
                 "--estimator", "ukf", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--estimator ukf" in err
    assert not out.exists()
