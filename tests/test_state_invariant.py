"""Whatever hrftc_init accepts and hrftc_step writes, the next hrftc_step accepts: random
accepted settings, poses, faults, noise and sensor glitches, closed loop in the batch engine's
C loop, and no run stopped."""

from dataclasses import replace

import numpy as np
import pytest

from hrftc_gen.symbolic import contract as accepted
from hrftc_gen.run.batch import BatchEngine
from hrftc_gen.symbolic.control import LAWS
from hrftc_gen.run.scenario import Fault, NoisePhase, SensorEvent, load_scenario
from hrftc_gen.run.backends import CBackend, EvaluationError
from hrftc_gen.run.sim import ClosedLoop, _true_signals, batch_closed_loops, controller_step
from hrftc_gen.emit.verify import contract_verdict

RUNS, DURATION = 96, 2.0


@pytest.fixture(scope="module")
def batch_engine(default_config):
    return BatchEngine(default_config, threads=2)


def _log_uniform(rng, low, high):
    return float(10 ** rng.uniform(np.log10(low), np.log10(high)))


def _random_runs(rng, count):
    base = replace(load_scenario("paper-table2"), duration=DURATION)
    runs = []
    for i in range(count):
        settings = {name: _log_uniform(rng, spec.low, spec.high) for name, spec in (
            ("P0", accepted.INITIAL_COVARIANCE), ("Q0", accepted.INITIAL_PROCESS_NOISE),
            ("R0", accepted.INITIAL_MEASUREMENT_NOISE))}
        faults = tuple(Fault(j + 1, float(rng.uniform(0.1, DURATION)), float(rng.uniform(0, 0.95)))
                       for j in range(3) if rng.random() < 0.5)
        noise = (NoisePhase(0.0, _log_uniform(rng, 1e-10, 1e-3), _log_uniform(rng, 1e-8, 1e-3)),)
        sensors = tuple(SensorEvent(str(rng.choice(["spike", "stuck", "dropout"])),
                                    int(rng.integers(1, 7)), float(rng.uniform(0, DURATION)),
                                    float(rng.uniform(0.001, 0.2)), float(rng.normal(0, 0.3)))
                        for _ in range(int(rng.integers(0, 6))))
        runs.append(replace(base, seed=10_000 + i, x0=tuple(rng.uniform(-2, 2, 6)),
                            filter=replace(base.filter, **settings), faults=faults,
                            noise=noise, sensors=sensors))
    return runs


@pytest.mark.parametrize("law", LAWS)
def test_no_accepted_start_leads_to_a_refused_step(batch_engine, default_config, law):
    rng = np.random.default_rng([17, LAWS.index(law)])
    threshold = _log_uniform(rng, accepted.THRESHOLD.low, accepted.THRESHOLD.high)
    scenarios = _random_runs(rng, RUNS)
    results = batch_closed_loops(batch_engine, default_config, scenarios, law, "ajukf", threshold,
                                 keep_states=False, stopped=True)  # the exact step, call by call
    stopped = [s for s, (truth, _, _) in zip(scenarios, results) if truth.status != 0]
    # A run may stop because the arm left the measurements' range (absurd settings drive it
    # off at the torque limit): the step refused its measurement, not its state.
    refused_state = [(s.filter, reason) for s in stopped
                     if (reason := _refusal(default_config, s, law, threshold)) is not None]
    assert not refused_state, refused_state[:3]
    assert len(stopped) <= RUNS // 20
    for truth, _, _ in results:
        if truth.status == 0:
            assert np.all(np.isfinite(truth.tau[:-1])) and np.abs(truth.tau[:-1]).max() > 0


def _refusal(config, scenario, law, threshold):
    """Run ``scenario`` sample by sample to the refused step: None when its measurement or
    references were outside their contracts, or the arm outside the plant's, else what was
    refused."""
    step = controller_step(config, "ajukf")
    engine = CBackend(config)
    t, rho, _, _, w, v = _true_signals(scenario, config.discretisation.Te)
    references = scenario.reference.evaluate(t)
    loop = ClosedLoop(engine, step, scenario, law, threshold)
    for k in range(len(t)):
        state = loop.state.copy()
        try:
            loop.sample(tuple(r[k] for r in references), rho[k], w[k] if k < len(t) - 1 else None,
                        v[k])
        except EvaluationError as error:
            if "plant_step" in str(error):  # the simulated arm left its range, not the state
                return None
            y = loop.y
            inputs_out = (contract_verdict(accepted.measurements(3, 3), y) != 0
                          or any(contract_verdict(((3, spec),), r[k]) != 0 for spec, r in
                                 zip((accepted.ANGLES, accepted.VELOCITIES,
                                      accepted.ACCELERATIONS), references)))
            state_ok = contract_verdict(step.state_contract, state) == 0
            return None if inputs_out and state_ok else f"sample {k}: {error}"
    return None


@pytest.mark.parametrize("field, value", [("x_hat", 1e4), ("stats", 1e12), ("stats", -1e12),
                                          ("P", 1e6)])
def test_an_accepted_state_at_its_bounds_steps_to_an_accepted_one(default_config, field, value):
    """A state at the edge of its contract (an angle estimate at 1e4 rad, every memory entry at
    ±1e12, every entry of P at 1e6), with a measurement at its bound too."""
    step = controller_step(default_config, "ajukf")
    state = step.initial_state(np.zeros(6), 10.0, 1e-10, 0.01, 0.045, 2.0, "hrftc")
    state[step.offsets()[field].start if field == "x_hat" else step.offsets()[field]] = value
    assert contract_verdict(step.state_contract, state) == 0
    for k in range(5):
        y = np.array([accepted.ANGLE_LIMIT, 0, 0, 0, 0, accepted.VELOCITY_LIMIT * (k % 2)])
        state = np.asarray(step.function(state, y, np.zeros(3), np.zeros(3), np.zeros(3))[0]).ravel()
        assert np.all(np.isfinite(state)) and contract_verdict(step.state_contract, state) == 0, k


def test_the_step_writes_a_state_its_contract_accepts(default_config):
    """Settings at the edges of what init accepts (P0 + Q0 beyond the covariance's range; all
    three at their least, whose statistics overflowed theirs at 1e-16) and a measurement a thousand
    rad off: every state the symbolic step writes is within the state's contract."""
    step = controller_step(default_config, "ajukf")
    low = accepted.INITIAL_COVARIANCE.low
    P_high, Q_high, R_high = (spec.high for spec in (accepted.INITIAL_COVARIANCE,
                                                     accepted.INITIAL_PROCESS_NOISE,
                                                     accepted.INITIAL_MEASUREMENT_NOISE))
    for P0, Q0, R0 in ((P_high, Q_high, 0.01), (low, low, low), (low, Q_high, low),
                       (P_high, Q_high, R_high)):
        state = step.initial_state(np.zeros(6), P0, Q0, R0, 0.045, 2.0, "hrftc")
        for k in range(20):
            assert contract_verdict(step.state_contract, state) == 0, (P0, Q0, R0, k)
            y = np.array([0.01 * k, 0, 0, 0, 0, 0]) + (1e3 if k == 5 else 0)
            state = np.asarray(step.function(state, y, np.zeros(3), np.zeros(3),
                                             np.zeros(3))[0]).ravel()
