"""Issue 5, point 2: sensor spikes, stuck values and dropouts neither move ρ̂ nor raise an alarm."""

from dataclasses import replace

import numpy as np
import pytest

from hrftc_gen.studies.calibrate import load_threshold
from hrftc_gen.errors import InputError
from hrftc_gen.run.scenario import (SensorEvent, glitched_noise, load_scenario, scenario_from_dict,
                                sensor_reading)
from hrftc_gen.run.sim import run_closed_loop, run_estimation, simulate_closed_loop

GLITCHES = "paper-table2-glitches"


#: The paper's Table 3: detection delays of paper-table2's faults (actuators 1, 2, 3), s.
PAPER_TABLE3_DELAYS = (0.070, 0.030, 0.050)


def _assert_paper_figures_hold(summary):
    """Through the glitches the detector still beats the paper's Table 3: every fault detected
    no later than the paper's, every loss within 0.01 (the paper's worst error is 0.0157), no
    false alarm. (Actuator 1's fault becomes visible only between 30 and 50 ms after it, see
    docs/estimation.md: its delay moves by a few ms with anything that moves the filter.)"""
    for actuator, paper in zip(summary["actuators"], PAPER_TABLE3_DELAYS):
        assert not actuator["false_alarm"], actuator
        assert actuator["detection_delay"] is not None, actuator
        assert 0 <= actuator["detection_delay"] <= paper, actuator
        assert abs(actuator["estimated_loss"] - actuator["fault_loss"]) <= 0.01, actuator


def test_the_packaged_glitches_are_the_issues():
    scenario = load_scenario(GLITCHES)
    assert replace(scenario, name="paper-table2", description="", sensors=()) == replace(
        load_scenario("paper-table2"), description="")
    spike, dropout = scenario.sensors
    sigma = np.sqrt(scenario.noise[0].measurement)
    assert (spike.kind, spike.channel, round(spike.duration / 1e-3)) == ("spike", 2, 50)
    assert spike.size == pytest.approx(10 * sigma, rel=1e-5)
    assert (dropout.kind, dropout.channel, dropout.duration) == ("dropout", 4, 0.1)


@pytest.mark.parametrize("controller", ["hrftc", "feedforward"])
def test_spike_and_dropout_on_paper_table2(c_engine, default_config, controller):
    scenario = load_scenario(GLITCHES)
    if controller == "feedforward":
        *_, summary = run_estimation(c_engine, default_config, scenario, "ajukf", backend="c",
                                     threshold=load_threshold())
    else:
        *_, summary = run_closed_loop(c_engine, default_config, scenario, "hrftc", "ajukf",
                                      backend="c", threshold=load_threshold())
    _assert_paper_figures_hold(summary)
    health = summary["health"]
    assert health["not_delivered"] == [0, 0, 0, 100, 0, 0]  # the dropout, sample for sample
    assert health["gated"][1] >= 1 and sum(health["gated"]) == health["gated"][1]
    assert health["P_positive_definite"] and health["finite"]


def test_a_spike_moves_neither_the_losses_nor_the_alarms(c_engine, default_config):
    """Before any fault: ρ̂ with the glitches stays within 0.005 of ρ̂ without them."""
    threshold = load_threshold()
    clean = replace(load_scenario("paper-table2"), faults=(), duration=3.0)
    glitchy = replace(clean, sensors=load_scenario(GLITCHES).sensors[:1])
    _, a, log_a = simulate_closed_loop(c_engine, default_config, clean, "hrftc", "ajukf", threshold)
    _, b, log_b = simulate_closed_loop(c_engine, default_config, glitchy, "hrftc", "ajukf",
                                       threshold)
    assert np.max(np.abs(a.x_hat[:, 6:] - b.x_hat[:, 6:])) <= 0.005
    assert not log_a.alarm.any() and not log_b.alarm.any()
    assert np.all(log_b.phi1 == 1.0)


def test_stuck_and_repeated_readings_are_not_delivered(c_engine, default_config):
    """A stuck velocity sensor repeats its reading: the filter counts it as not delivered
    (from the second sample on) instead of reading a loss into it."""
    scenario = replace(load_scenario("paper-table2"), faults=(), duration=4.0,
                       sensors=(SensorEvent("stuck", 5, 2.5, 0.08),))
    *_, summary = run_closed_loop(c_engine, default_config, scenario, "hrftc", "ajukf",
                                  backend="c", threshold=load_threshold())
    assert summary["health"]["not_delivered"] == [0, 0, 0, 0, 79, 0]
    assert summary["health"]["loss_jumps"] == [[], [], []]
    assert not any(a["false_alarm"] for a in summary["actuators"])


def test_symbolic_and_c_treat_missing_channels_alike(c_engine, symbolic_engine, default_config):
    scenario = replace(load_scenario(GLITCHES), duration=0.3,
                       sensors=(SensorEvent("dropout", 1, 0.1, 0.05),
                                SensorEvent("spike", 6, 0.2, 0.01, 0.5)))
    runs = [simulate_closed_loop(engine, default_config, scenario, "hrftc", "ajukf", 0.04)
            for engine in (c_engine, symbolic_engine)]
    assert np.isnan(runs[0][0].y[100:150, 0]).all()
    assert np.array_equal(runs[0][1].gated, runs[1][1].gated)
    assert (runs[0][1].gated[100:150, 0] == 2).all()
    for a, b in ((runs[0][0].tau, runs[1][0].tau), (runs[0][1].x_hat, runs[1][1].x_hat)):
        assert np.max(np.abs(a - b)) <= 1e-9


def test_sensors_apply_the_events_sample_by_sample():
    events = (SensorEvent("spike", 1, 0.0, 0.002, 1.0), SensorEvent("stuck", 2, 0.001, 0.002),
              SensorEvent("dropout", 3, 0.002, 0.001), SensorEvent("stuck", 4, 0.0005, 0.002))
    t = np.arange(4) * 1e-3
    v = glitched_noise(events, t, np.zeros((4, 6)))
    reads, last = [], np.full(6, np.nan)
    for k in range(4):
        last = sensor_reading(last, np.full(6, float(k)), v[k])
        reads.append(last)
    assert [r[0] for r in reads] == [1.0, 2.0, 2.0, 3.0]
    assert [r[1] for r in reads] == [0.0, 1.0, 1.0, 3.0]
    assert np.isnan(reads[2][2]) and not np.isnan(reads[1][2]) and not np.isnan(reads[3][2])
    # Between samples, a sensor sticks at what it delivered at the last sample before.
    assert [r[3] for r in reads] == [0.0, 0.0, 0.0, 3.0]


@pytest.mark.parametrize("event, fragment", [
    ({"kind": "glitch", "channel": 1, "time": 1.0, "duration": 0.1},
     "sensors[0].kind: expected one of \"spike\", \"stuck\", \"dropout\""),
    ({"kind": "spike", "channel": 7, "time": 1.0, "duration": 0.1, "size": 1.0},
     "sensors[0].channel: expected an integer in 1..6"),
    ({"kind": "spike", "channel": 1, "time": 1.0, "duration": 0.1}, "sensors[0].size: missing"),
    ({"kind": "dropout", "channel": 1, "time": 1.0, "duration": 0.1, "size": 1.0},
     "sensors[0].size: only a spike has a size"),
    ({"kind": "dropout", "channel": 1, "time": 1.0}, "sensors[0].duration: missing"),
    ({"kind": "dropout", "channel": 1, "time": 1.0, "duration": 0.0},
     "sensors[0].duration: expected a finite number > 0"),
    ({"kind": "stuck", "channel": 1, "time": 99.0, "duration": 0.1}, "sensors[0].time"),
])
def test_bad_sensor_events_are_one_line_errors(event, fragment):
    with pytest.raises(InputError) as error:
        scenario_from_dict({"sensors": [event]}, "bad.toml")
    assert fragment in str(error.value) and "\n" not in str(error.value)


def test_channels_back_from_a_long_blackout_are_readmitted_not_gated(default_config):
    """Every sensor dark for 10 s, 20 seeds: the estimate drifts from the arm meanwhile (by up
    to 21 rad), so the first readings back are large innovations. They are used
    (re-acquisition), not gated as spikes for up to gate_patience samples, and raise no alarm
    (before: θ3 gated for 1 s in 4 of 20 seeds, three of them alarming); the laws re-join the
    reference from where the arm is, the sliding-mode law holding each joint on the re-joined
    reference meanwhile, and the arm is within 0.1 rad of the reference from 0.74 s after the
    return on in every seed (before: 1.5-2.9 s, overshooting by up to 4 rad on the way). The
    process noise is 1e-7, at which the healthy arm tracks within 0.03 rad; at paper-table2's
    1e-5 the H∞ law's own tracking error reaches 0.18-0.25 rad without any blackout."""
    from hrftc_gen.run.batch import BatchEngine
    from hrftc_gen.run.scenario import NoisePhase
    from hrftc_gen.run.sim import batch_closed_loops
    base = replace(load_scenario("paper-table2"), duration=16.0, faults=(),
                   noise=(NoisePhase(0.0, 1e-7, 1e-5),))
    dark = tuple(SensorEvent("dropout", channel, 3.0, 10.0) for channel in range(1, 7))
    scenarios = [replace(base, seed=3000 + s, sensors=dark) for s in range(20)]
    runs = batch_closed_loops(BatchEngine(default_config), default_config, scenarios, "hrftc",
                              "ajukf", load_threshold(), keep_states=False)
    drift, back = [], []
    for truth, estimates, log in runs:
        returned = truth.t >= 13.0 - 1e-9
        assert np.all(estimates.gated[returned] == 0)
        assert not log.alarm[returned].any()
        error = np.abs(truth.x[:, :3] - truth.theta_ref).max(axis=1)
        drift.append(error[np.searchsorted(truth.t, 13.0)])
        outside = truth.t[returned & (error >= 0.1)]
        back.append(outside[-1] - 13.0 if outside.size else 0.0)
    assert max(back) <= 1.0, back
    assert max(drift) > 3.0  # the blackout did leave the arm far off
