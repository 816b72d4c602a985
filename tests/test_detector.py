"""The detector beyond the packaged scenarios: the excitation measure against an independent
computation, the rate bounds, the randomised family, and the loss-jump test on coupled and
simultaneous faults and on a change of the noise."""

import json
from dataclasses import replace
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from hrftc_gen.studies.calibrate import load_threshold, rate_bound
from hrftc_gen.studies.campaign import load_spec, rate_upper_bound
from hrftc_gen.symbolic.config import load_config
from hrftc_gen.symbolic.estimation import filter_step
from hrftc_gen.studies.excitation import (VISIBLE, fault_excitation, information,
                                          isolated_information)
from hrftc_gen.run.scenario import Fault, NoisePhase, load_scenario
from hrftc_gen.run.sim import actuator_outcomes, simulate_closed_loop


def test_visible_is_a_99_percent_test_at_one_false_alarm_in_ten_hours():
    assert VISIBLE == pytest.approx((5.74 + 2.33) ** 2, rel=2e-3)


def test_the_information_equals_a_kalman_filter_that_estimates_the_jump(default_config):
    """F from the signature recursion against an independent computation: a Kalman filter of
    one joint's angle and velocity augmented with the jump as an unknown constant, started in
    the steady state with a vague prior on the jump; the information it gains about the jump
    over the window is F."""
    arm, Te = default_config.plant(), 1e-3
    L, q, r = 40, 2e-6, 1e-5
    theta = np.tile([0.1, 0.4, -0.3], (L, 1))
    tau = np.tile([3.0, -2.0, 1.5], (L, 1))
    F = information(arm, theta, tau, np.full(L, q), np.full(L, r), Te, [L])[0]
    D = np.asarray(arm.mass_matrix(theta[0]))
    b = -Te * np.linalg.inv(D)[0, 0] * tau[0, 0]  # joint 1: its velocity only
    A = np.array([[1.0, Te, 0.0], [0.0, 1.0, b], [0.0, 0.0, 1.0]])
    H = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    predicted = solve_discrete_are(A[:2, :2].T, np.eye(2), q * np.eye(2), r * np.eye(2))
    prior = 1e6
    P = np.zeros((3, 3))  # at the jump: the steady state's posterior, the jump's vague prior
    P[:2, :2] = predicted - predicted @ np.linalg.inv(predicted + r * np.eye(2)) @ predicted
    P[2, 2] = prior
    for _ in range(L):  # the jump acts from the step after it: predict, then measure
        P = A @ P @ A.T + np.diag([q, q, 0.0])
        S = H @ P @ H.T + r * np.eye(2)
        P = P - P @ H.T @ np.linalg.inv(S) @ H @ P
    gained = 1 / P[2, 2] - 1 / prior
    assert F[0, 0] == pytest.approx(gained, rel=1e-6)
    assert isolated_information(F, 0) == pytest.approx(F[0, 0])  # joint 1 is on its own


def test_excitation_grows_with_the_loss_squared_and_vanishes_without_torque(default_config):
    arm = default_config.plant()
    t = np.arange(2001) * 1e-3
    x = np.zeros((t.size, 6))
    x[:, :3] = [0.1, 0.4, -0.3]
    tau = np.zeros((t.size, 3))
    tau[:, 1] = 4.0
    q, r = np.full(t.size, 1e-5), np.full(t.size, 1e-5)
    small = fault_excitation(arm, t, x, tau, q, r, 2, 0.5, 0.1)
    large = fault_excitation(arm, t, x, tau, q, r, 2, 0.5, 0.3)
    for window in small:
        assert large[window] == pytest.approx(9 * small[window], rel=1e-12)
    assert small["30ms"] < small["50ms"] < small["1s"]
    assert fault_excitation(arm, t, x, tau, q, r, 1, 0.5, 0.5)["1s"] == 0.0  # τ1 = 0
    # Joints 2 and 3 overlap: with both pushing, telling them apart costs information.
    both = tau.copy()
    both[:, 2] = 4.0
    F = information(arm, x[:50, :3], both[:50], q[:50], r[:50], 1e-3, [50])[0]
    assert isolated_information(F, 1) < F[1, 1]


def test_rate_bounds_from_counts():
    # No alarm in 30 hours: at most 1 in 10 hours at 95 % (χ²(0.95; 2) / 2 = 2.996).
    assert rate_upper_bound(0, 30.0) == pytest.approx(2.9957 / 30, rel=1e-4)
    assert rate_upper_bound(5, 10.0) > 0.5
    # Clopper-Pearson on runs: none of n runs of T hours alarmed.
    assert rate_bound(0, 1000, 0.01, 0.95) == pytest.approx(-np.log(0.05) / 10, rel=1e-3)
    assert rate_bound(3, 3, 0.01, 0.95) == float("inf")


def test_family_draws_are_reproducible_and_in_their_ranges():
    spec = load_spec("generalisation-tuning")
    family = spec.family
    for draw in range(40):
        scenario, _ = spec.scenario(draw)
        again, _ = spec.scenario(draw)
        assert scenario == again
        ref = scenario.reference
        assert all(family.amplitude[0] <= a <= family.amplitude[1] for a in ref.amplitude)
        assert all(family.frequency[0] <= f <= family.frequency[1] for f in ref.frequency)
        assert all(1 <= h <= 4 for h in ref.harmonics)
        assert all(abs(a) <= family.pose for a in scenario.x0[:3])
        assert len({f.actuator for f in scenario.faults}) == len(scenario.faults) <= 3
        for fault in scenario.faults:
            assert 2.2 - 1e-9 <= fault.time <= 9.0 + 1e-9 and 0.1 <= fault.loss <= 0.9
        levels = sorted(scenario.noise, key=lambda p: p.start)
        assert len(levels) <= 3
        for before, after in zip(levels, levels[1:]):
            assert 1e-4 - 1e-12 <= after.process / before.process <= 1e4 + 1e-6
            assert 1e-2 - 1e-12 <= after.measurement / before.measurement <= 1e2 + 1e-6
        assert all(1e-9 <= p.process <= 1e-4 and 1e-6 <= p.measurement <= 1e-4 for p in levels)


def _closed_loop(engine, config, scenario, threshold=None):
    truth, estimates, log = simulate_closed_loop(engine, config, scenario, "hrftc", "ajukf",
                                                 load_threshold() if threshold is None
                                                 else threshold)
    return actuator_outcomes(scenario, truth.t, log.alarm, estimates.x_hat)


def _assert_found_without_false_alarm(outcomes):
    """Every fault detected within 50 ms and its loss estimated within 0.01; no false alarm."""
    for fault, detected, estimate, false_alarm in outcomes:
        assert not false_alarm, outcomes
        if fault is not None:
            assert detected is not None and detected - fault.time <= 0.05, (fault, detected)
            assert abs(estimate - fault.loss) <= 0.01, (fault, estimate)


def _noise_rise(seed):
    """The issue's case: on a healthy arm the process noise rises 10⁴× and the measurement
    noise 10× for three seconds."""
    return replace(load_scenario("paper-table2"), faults=(), seed=seed,
                   noise=(NoisePhase(0.0, 1e-9, 1e-5), NoisePhase(4.0, 1e-5, 1e-4),
                          NoisePhase(7.0, 1e-9, 1e-5)))


@pytest.mark.parametrize("faults", [
    (Fault(2, 3.0, 0.5), Fault(3, 3.0, 0.4)),        # the coupled joints fail together
    (Fault(2, 3.0, 0.6), Fault(3, 3.04, 0.3)),       # one shortly after the other
    (Fault(1, 3.0, 0.7), Fault(3, 3.0, 0.7)),        # decoupled joints together (table 4)
])
def test_coupled_and_simultaneous_faults_are_isolated(c_engine, default_config, faults):
    scenario = replace(load_scenario("paper-table2"), duration=6.0, faults=faults, seed=11)
    _assert_found_without_false_alarm(_closed_loop(c_engine, default_config, scenario))


def test_a_rise_of_the_noise_is_no_loss(c_engine, default_config):
    """The issue's noise rise (27 actuator false alarms in 20 runs before)."""
    alarms = 0
    for seed in range(6):
        outcomes = _closed_loop(c_engine, default_config, _noise_rise(1000 + seed))
        alarms += sum(false for *_, false in outcomes)
    assert alarms == 0


CONFIGS = Path(__file__).resolve().parents[1] / "hrftc_gen" / "configs"


@pytest.fixture(scope="module")
def angle_witness():
    """The packaged opt-in configuration whose loss-jump windows the angles witness, its
    calibrated threshold, and its generated C."""
    from hrftc_gen.run.backends import CBackend
    config = load_config(CONFIGS / "angle-witness.toml")
    threshold = load_threshold(CONFIGS / "angle-witness-detector.json")
    return config, threshold, CBackend(config)


def test_the_angle_witness_config_is_the_one_its_threshold_was_calibrated_for(angle_witness):
    config, _, _ = angle_witness
    record = json.loads((CONFIGS / "angle-witness-detector.json").read_text())
    assert record["generator_config_sha256"] == config.sha256()
    assert record["campaign"] == "generalisation-healthy-tuning"  # the tuning seeds
    drift = filter_step(config.plant(), "ajukf", replace(config.filter, jump_witness="drift"))
    angles = filter_step(config.plant(), "ajukf", config.filter)
    # the velocities' sums and the signature's direction are the drift test's alone
    assert [name for name, _ in drift.window_parts(2)] == [
        "level", "unseen", "G", "J", "angles", "velocities", "S", "weight"]
    assert [name for name, _ in angles.window_parts(2)] == [
        "level", "unseen", "G", "J", "angles", "weight"]
    assert angles.n_stats == drift.n_stats - sum(m + m * m for m, _ in drift.window_starts)
    # the C API's and the FMU's words for the residual follow the config's five deviations
    from hrftc_gen.emit.fmu import controller_fmu
    from hrftc_gen.run.sim import controller_step
    layout = {field.name: field.doc for field in controller_step(config, "ajukf").layout}
    assert "rho_hat_j less 5 sd" in layout["threshold"]
    starts = {"x_hat0": [0.0] * 6, "P0": 10.0, "Q0": 1e-10, "R0": 0.01, "threshold": 0.03,
              "warmup": 2.0}
    parts = {part.name: part.description for part in controller_fmu(starts, 5.0).parts}
    assert "less 5 sd" in parts["threshold"] and "less 5 sd" in parts["residual"]


def test_with_the_angles_as_witnesses_a_rise_of_the_noise_is_no_loss_and_faults_are_found(
        angle_witness):
    """The issue's noise rise on a healthy arm, and the coupled and decoupled faults of the
    test above, under the angle witness and its own threshold."""
    config, threshold, engine = angle_witness
    for seed in range(4):
        outcomes = _closed_loop(engine, config, _noise_rise(1000 + seed), threshold)
        assert not any(false for *_, false in outcomes)
    for faults in ((Fault(2, 3.0, 0.5), Fault(3, 3.0, 0.4)), (Fault(1, 3.0, 0.7), Fault(3, 3.0, 0.7))):
        scenario = replace(load_scenario("paper-table2"), duration=6.0, faults=faults, seed=11)
        _assert_found_without_false_alarm(_closed_loop(engine, config, scenario, threshold))


def test_the_angle_witness_refuses_a_window_whose_angles_drift_with_its_jump(default_config):
    """A window of joint 1 at the sizes of a replayed false jump after a rise of Q (statistic
    39, weight Σc² 2.73): with white angle sums the jump stands, with the angles' χ² at 15.9
    per unit weight (inside the drift test's 16.3 at 1e-3) it is refused."""
    options = replace(default_config.filter, jump_witness="angles")
    step = filter_step(default_config.plant(), "ajukf", options)
    parts = step.window_parts(1)[2:]
    assert [name for name, _ in parts] == ["G", "J", "angles", "weight"]
    sums = {name: ca.SX.sym(name, size) for name, size in parts}
    score, ok, jumps, _ = step._window_answer(sums, 1, [(0,)], (0,), ca.SX.zeros(3))
    answer = ca.Function("answer", list(sums.values()), [score, ok, jumps])
    weight, size = 2.73, 0.3
    J = 39 / size ** 2
    for angles, accepted in (([1.0, -1.0, 0.5], 1), ([5.0, 3.0, 2.95], 0)):
        assert sum(a * a for a in angles) / weight < 16.3
        got_score, got_ok, got_jumps = answer(size * J, J, angles, weight)
        assert float(got_score) == pytest.approx(39) and float(got_jumps[0]) == pytest.approx(size)
        assert float(got_ok) == accepted, angles


@pytest.mark.parametrize("restarts", [False, True])
def test_alternating_angle_innovations_restart_the_noise_moments_when_asked(default_config,
                                                                            restarts):
    options = replace(default_config.filter, witness_lag_restarts=restarts)
    step = filter_step(default_config.plant(), "ajukf", options)
    stats, used = ca.SX.sym("stats", step.n_stats), ca.SX.sym("used", 6)
    xi, Pyy = ca.SX.sym("xi", 6), ca.SX.sym("Pyy", 6, 6)
    witness = step._witness(step.split_stats(stats), used, xi, Pyy)
    changed = ca.Function("changed", [stats, used, xi, Pyy], [witness["changed"]])
    layout = dict(step.stats_layout)
    memory = {name: np.zeros(size) for name, size in layout.items()}
    memory["witness"] = np.array([1.0, 1.0, -0.5, 0.0])  # fast, slow, lag −0.5, no hold
    memory["witness_last"] = np.ones(3)
    flip = np.r_[-np.ones(3), np.zeros(3)]  # each angle innovation the opposite of the last
    state = np.hstack([memory[name] for name in layout])
    assert float(changed(state, np.ones(6), flip, np.eye(6))) == float(restarts)
    memory["witness"][2] = 0.0  # white: no restart either way
    state = np.hstack([memory[name] for name in layout])
    assert float(changed(state, np.ones(6), flip, np.eye(6))) == 0.0


def test_a_jump_the_data_after_it_do_not_bear_out_raises_no_alarm():
    """Replayed from the tuning seeds (tests/data/false-jump-after-noise-rise.json): 18 ms
    after the process noise rose 43×, the angle witness's test accepts a jump of 0.74 on
    joint 1 from a window whose information the lagging Q̂ overstates. Trusted at its window's
    information (jump_variance = 1) the jump's residual clears 0.1 at once, an alarm at any
    threshold calibrate would choose; trusted as half of it, the next samples take the loss
    back before the residual reaches 0.03. Same jump, same sample: only P's entry differs."""
    case = json.loads((Path(__file__).parent / "data" / "false-jump-after-noise-rise.json")
                      .read_text())
    config = load_config(CONFIGS / "angle-witness.toml")
    peaks, jumps, variances = {}, {}, {}
    for trust in (1.0, 2.0):
        step = filter_step(config.plant(), "ajukf", replace(config.filter, jump_variance=trust))
        f, n = step.function, step.n
        state = [np.array(case["x_hat"]), np.array(case["P"]).reshape(n, n, order="F"),
                 np.array(case["Q_hat"]).reshape(n, n, order="F"),
                 np.array(case["R_hat"]).reshape(6, 6, order="F"), np.array(case["stats"]),
                 np.array(case["k"])]
        residuals = []
        for tau, y in zip(case["tau"], case["y"]):
            out = dict(zip(f.name_out(), f(*state, tau, y)))
            if float(out["jumps"][0]) and trust not in jumps:  # the first jump of joint 1
                jumps[trust] = (int(float(out["k_next"])), float(out["x_hat_next"][6]))
                variances[trust] = float(out["P_next"][6, 6])
            residuals.append(float(out["residual"][0]))
            state = [np.asarray(o) for o in list(out.values())[:6]]
        peaks[trust] = max(residuals)
    assert jumps[1.0][0] == jumps[2.0][0] and jumps[1.0][1] == pytest.approx(jumps[2.0][1])
    assert jumps[1.0][1] > 0.7
    assert variances[2.0] == pytest.approx(2 * variances[1.0], rel=1e-9)
    assert peaks[1.0] > 0.1 and peaks[2.0] < 0.03, peaks
