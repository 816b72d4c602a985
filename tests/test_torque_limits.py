"""Torque limits and the smoothed sliding-mode command ([control] tau_max, ftc_smoothing), and
the summary's measure of the torque's sample-to-sample part (docs/control.md)."""

import math
from dataclasses import replace

import numpy as np
import pytest

from hrftc_gen.run.batch import BatchEngine
from hrftc_gen.symbolic.config import config_from_dict
from hrftc_gen.symbolic.control import ControlLaws
from hrftc_gen.errors import InputError
from hrftc_gen.run.scenario import load_scenario
from hrftc_gen.run.sim import (SMOOTHNESS_WINDOW, _TorqueSmoothness, run_closed_loop,
                           torque_sample_to_sample)

THRESHOLD = 0.045


def test_config_reads_and_checks_the_limits():
    config = config_from_dict({"control": {"tau_max": [10, 20, 30], "ftc_smoothing": 0.02}}, "c")
    assert config.control.tau_max == (10.0, 20.0, 30.0)
    assert config.control.ftc_smoothing == 0.02
    for bad in ({"tau_max": [10, 20]}, {"tau_max": [10, 0, 10]}, {"tau_max": 5},
                {"ftc_smoothing": -0.1}, {"ftc_smoothing": 2.0}):
        with pytest.raises(InputError) as error:
            config_from_dict({"control": bad}, "c.toml")
        message = str(error.value)
        assert "\n" not in message and "c.toml" in message and next(iter(bad)) in message


def test_torque_limit_and_low_pass(default_config):
    arm = default_config.plant()
    options = replace(default_config.control, tau_max=(1.0, 2.0, 3.0), ftc_smoothing=0.01)
    laws = ControlLaws(arm, options)
    clipped = np.array(laws.torque_limit(np.array([5.0, -5.0, 1.5]))).ravel()
    assert clipped.tolist() == [1.0, -2.0, 1.5]
    # A unit step through the low-pass: 1 − a^n after n samples, a = exp(−Te / T).
    a, v = math.exp(-arm.Te / 0.01), np.zeros(3)
    for n in range(1, 6):
        command, kept = laws.smoothed_command(v, np.ones(3))
        v = np.array(kept).ravel()
        assert np.allclose(np.array(command).ravel(), 1 - a ** n, rtol=0, atol=1e-15)
    plain = ControlLaws(arm, replace(options, ftc_smoothing=0.0))
    command, kept = plain.smoothed_command(None, np.array([1.0, 2.0, 3.0]))
    assert np.array(command).ravel().tolist() == [1.0, 2.0, 3.0] and kept is None
    assert laws.limits_torque and not ControlLaws(arm, default_config.control).limits_torque


def test_the_state_holds_the_low_pass_only_when_there_is_one(default_config):
    from hrftc_gen.run.sim import controller_step
    smooth = config_from_dict({"control": {"ftc_smoothing": 0.02}}, "c")
    assert "v_ftc" not in [f.name for f in controller_step(default_config, "ajukf").layout]
    assert "v_ftc" in [f.name for f in controller_step(smooth, "ajukf").layout]


def test_a_steady_torque_has_no_sample_to_sample_part():
    # the run's first and last half-windows, whose means are not centred, are left out
    steady, k = np.full((600, 3), 10.0), np.arange(600)
    assert torque_sample_to_sample(steady, k >= 300, k >= 0) == ([0.0] * 3, [0.0] * 3)


def test_smoothness_is_the_same_streamed_and_whole():
    rng = np.random.default_rng(3)
    tau = rng.normal(size=(1000, 3)) + np.linspace(0, 5, 1000)[:, None]
    phi1 = np.where(np.arange(1000) < 400, 1.0, 0.3)
    warm = np.arange(1000) >= 100
    later = phi1 < 1
    streamed = _TorqueSmoothness(3)
    for start in range(0, 1000, 37):
        streamed.add(tau[start:start + 37], later[start:start + 37], warm[start:start + 37])
    assert torque_sample_to_sample(tau, later, warm) == streamed.result()
    # against numpy: the centred mean, the last half-window left out
    kernel = np.ones(SMOOTHNESS_WINDOW) / SMOOTHNESS_WINDOW
    mean = np.stack([np.convolve(c, kernel, "same") for c in tau.T], axis=1)
    half, k = SMOOTHNESS_WINDOW // 2, np.arange(1000)
    keep = (k >= half) & (k < 1000 - half) & (np.abs(k - 400) > half)  # not near an end, the mark
    after = (k >= 400) & keep
    before = (k >= 100) & (k < 400) & keep
    expected = np.sqrt(((tau - mean)[after] ** 2).sum(0) / (tau[after] ** 2).sum(0))
    assert np.allclose(torque_sample_to_sample(tau, later, warm)[1], expected)
    expected = np.sqrt(((tau - mean)[before] ** 2).sum(0) / (tau[before] ** 2).sum(0))
    assert np.allclose(torque_sample_to_sample(tau, later, warm)[0], expected)
    # the mark at a chunk's edge: the samples before it were given out in the chunk before
    for size in (400, 395, 405, 410, 411):
        streamed = _TorqueSmoothness(3)
        for start in range(0, 1000, size):
            streamed.add(tau[start:start + size], later[start:start + size],
                         warm[start:start + size])
        assert torque_sample_to_sample(tau, later, warm) == streamed.result()


@pytest.fixture(scope="module")
def limited():
    """The smoothed sliding-mode command and a torque limit the switch transient reaches."""
    config = config_from_dict({"control": {"ftc_smoothing": 0.02, "tau_max": [60, 60, 60]}},
                              "limited")
    return config, BatchEngine(config)


def test_smoothed_hrftc_keeps_its_detections_within_its_limit(limited, c_engine, default_config):
    config, engine = limited
    scenario = load_scenario("paper-table2")
    truth, _, _, summary = run_closed_loop(engine, config, scenario, "hrftc", "ajukf",
                                           backend="c", threshold=THRESHOLD)
    assert np.abs(truth.tau).max() <= 60.0
    assert np.isclose(np.abs(truth.tau).max(), 60.0)  # the limit is reached, not only set
    for actuator in summary["actuators"]:
        assert not actuator["false_alarm"]
        assert actuator["detection_delay"] <= 0.050
        assert abs(actuator["estimated_loss"] - actuator["fault_loss"]) <= 0.01
    smooth = summary["control"]["torque_sample_to_sample"]["after_switch"]
    _, _, _, plain = run_closed_loop(c_engine, default_config, scenario, "hrftc", "ajukf",
                                     backend="c", threshold=THRESHOLD)
    rough = plain["control"]["torque_sample_to_sample"]["after_switch"]
    assert max(smooth) <= 0.05 < min(rough)
    for ours, before in zip(summary["control"]["faults"], plain["control"]["faults"]):
        assert ours["tracking_rms_next_second"] <= 1.5 * before["tracking_rms_next_second"]
