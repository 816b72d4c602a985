"""Estimation-only runs of the paper's scenarios, on the generated C: the acceptance figures."""

import csv
import json
from dataclasses import replace

import numpy as np
import pytest

from hrftc_gen.studies.calibrate import load_threshold, validate
from hrftc_gen.cli import main
from hrftc_gen.run.scenario import load_scenario
from hrftc_gen.run.sim import run_estimation


def _run(engine, config, name, estimator, **changes):
    scenario = replace(load_scenario(name), **changes)
    return run_estimation(engine, config, scenario, estimator, backend=engine.name,
                          threshold=load_threshold())


@pytest.mark.parametrize("name", ["paper-table2", "paper-table4"])
def test_ajukf_detects_every_fault_within_50_ms_and_estimates_within_001(c_engine,
                                                                          default_config, name):
    _, _, summary = _run(c_engine, default_config, name, "ajukf")
    for actuator in summary["actuators"]:
        assert not actuator["false_alarm"], actuator
        assert actuator["detection_delay"] is not None, actuator
        assert 0 <= actuator["detection_delay"] <= 0.050, actuator
        assert abs(actuator["estimated_loss"] - actuator["fault_loss"]) <= 0.01, actuator
    assert summary["health"]["P_positive_definite"]


def test_aukf_converges_under_unknown_noise_and_ukf_does_not(c_engine, default_config):
    aukf = _run(c_engine, default_config, "paper-unknown-noise", "aukf")[2]["estimation"]
    ukf = _run(c_engine, default_config, "paper-unknown-noise", "ukf")[2]["estimation"]
    sigma = np.sqrt(1e-5)
    assert max(aukf["position_rms_after_2s"]) < sigma
    assert aukf["fraction_within_3sigma_after_2s"] > 0.99
    assert min(ukf["position_rms_after_2s"]) > 3 * sigma
    assert ukf["fraction_within_3sigma_after_2s"] < 0.5


def test_aukf_keeps_tracking_through_the_noise_jumps(c_engine, default_config):
    truth, est, _ = _run(c_engine, default_config, "paper-varying-noise", "aukf")
    sigma = np.sqrt(truth.measurement)
    inside = np.all(np.abs(est.x_hat[:, :3] - truth.x[:, :3]) <= 3 * sigma[:, None], axis=1)
    for start, stop in ((2.0, 4.0), (4.2, 8.0), (8.2, 12.0)):
        window = (truth.t >= start) & (truth.t < stop)
        assert inside[window].mean() > 0.98, (start, inside[window].mean())


def test_symbolic_and_c_backends_give_the_same_run(c_engine, symbolic_engine, default_config):
    runs = [_run(engine, default_config, "paper-table2", "ajukf")[:2]
            for engine in (c_engine, symbolic_engine)]
    (truth_c, est_c), (truth_s, est_s) = runs
    assert truth_c.t[-1] == pytest.approx(10.0)
    np.testing.assert_allclose(truth_c.x, truth_s.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(est_c.x_hat, est_s.x_hat, rtol=0, atol=1e-9)
    np.testing.assert_allclose(est_c.P, est_s.P, rtol=0, atol=1e-9)


def test_monte_carlo_validation_of_the_paper_scenarios(default_config):
    report = validate(2, load_threshold(), config=default_config, workers=1)
    assert set(report["scenarios"]) == {f"{name} ({loop})" for name in ("paper-table2",
                                                                        "paper-table4")
                                        for loop in ("hrftc", "feedforward")}
    for name, row in report["scenarios"].items():
        assert row["runs"] == 2 and row["faults"] == 6 and row["runs_stopped"] == 0, name
        assert row["missed"] == 0 and row["within_50ms"] >= 5, (name, row)
        assert row["max_loss_error"] < 0.02, (name, row)


def test_simulate_cli_writes_csv_summary_and_figures(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["simulate", "--scenario", "paper-table2", "--estimator", "ajukf",
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "paper-table2: feedforward with ajukf on the c backend" in printed
    summary = json.loads((out / "summary.json").read_text())
    for key in ("scenario", "backend", "controller", "estimator", "actuators", "tracking_rms",
                "max_abs_tau"):
        assert key in summary
    assert summary["controller"] == "feedforward" and len(summary["actuators"]) == 3
    assert {"index", "fault_time", "fault_loss", "detected_time", "estimated_loss",
            "false_alarm"} <= set(summary["actuators"][0])
    with (out / "trajectory.csv").open() as handle:
        rows = list(csv.reader(handle))
    assert rows[0][:2] == ["time", "x1"] and "rho1_hat" in rows[0] and "alarm3" in rows[0]
    assert len(rows) == 10002
    assert sorted(p.name for p in (out / "figures").iterdir()) == ["losses.png", "noise.png",
                                                                    "position_error.png"]
    assert (out / "figures" / "losses.png").read_bytes()[:4] == b"\x89PNG"


def test_simulate_no_plots_and_jukf(tmp_path):
    out = tmp_path / "jukf"
    assert main(["simulate", "--scenario", "paper-table4", "--estimator", "jukf", "--no-plots",
                 "--out", str(out)]) == 0
    assert not (out / "figures").exists()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["estimator"] == "jukf"


@pytest.fixture
def short_healthy_spec(tmp_path):
    """The healthy tuning family cut to 3 s runs (1 s armed)."""
    spec = tmp_path / "short.toml"
    spec.write_text('extends = "generalisation-healthy-tuning"\nname = "short"\nduration = 3.0\n'
                    'chunk = 8\n')
    return spec


def test_calibrate_cli_writes_threshold_with_its_bound(short_healthy_spec, tmp_path, capsys):
    out = tmp_path / "detector.json"
    assert main(["calibrate", "--campaign", str(short_healthy_spec), "--hours", "0.004",
                 "--false-alarm-rate", "2000", "--workers", "1", "--no-progress",
                 "--campaign-out", str(tmp_path / "runs"), "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["runs"] == 15 and data["hours"] == pytest.approx(15 / 3600)
    assert data["rate_upper"] <= 2000 and data["threshold"] == data["by_threshold"][0][
        "threshold"] or data["by_threshold"][0]["rate_upper"] > 2000
    chosen = next(r for r in data["by_threshold"] if r["threshold"] == data["threshold"])
    assert chosen["rate_upper"] == data["rate_upper"] <= 2000
    # Clopper-Pearson with no alarm in 15 runs of 1 s: -ln(0.05) / 15 s ≈ 719 an hour.
    quiet = [r for r in data["by_threshold"] if r["runs_alarmed"] == 0]
    assert quiet and quiet[0]["rate_upper"] == pytest.approx(-np.log(0.05) * 3600 / 15, rel=1e-3)
    assert "at most" in capsys.readouterr().out


def test_calibrate_says_when_no_threshold_meets_the_rate(short_healthy_spec, tmp_path, capsys):
    assert main(["calibrate", "--campaign", str(short_healthy_spec), "--hours", "0.004",
                 "--false-alarm-rate", "0.1", "--workers", "1", "--no-progress",
                 "--campaign-out", str(tmp_path / "runs"), "--out", str(tmp_path / "d.json")]) == 2
    message = capsys.readouterr().err.strip()
    assert "no threshold up to 0.2 keeps the false alarms below 0.1 an hour" in message
    assert "\n" not in message and not (tmp_path / "d.json").exists()


@pytest.mark.parametrize("argv, fragment", [
    (["--false-alarm-rate", "-1"], "expected a rate per hour"),
    (["--confidence", "1.5"], "expected a number in (0, 1)"),
    (["--hours", "0"], "expected a number of hours"),
    (["--campaign", "generalisation"], "expected a family spec without faults"),
])
def test_calibrate_rejects_bad_settings(argv, fragment, tmp_path, capsys):
    try:  # argparse stops on a malformed number, the tool returns on a wrong spec
        code = main(["calibrate", *argv, "--out", str(tmp_path / "d.json"), "--no-progress"])
    except SystemExit as stop:
        code = stop.code
    assert code == 2
    err = capsys.readouterr().err
    assert fragment in err.strip().splitlines()[-1] and not (tmp_path / "d.json").exists()
