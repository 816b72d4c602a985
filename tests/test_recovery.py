"""Issue 17: the generated controller never leaves the arm without torque.

Each case is driven through the public struct API only (``hrftc_init``, ``hrftc_step``), the
loop closed on ``hrftc_plant_step``, 20 noise seeds each: settings the maths cannot honour are
refused at init, a state corrupted in the middle of a run (the faults of ``paper-table2``
diagnosed and compensated) is recovered at once and the arm stays within 0.1 rad of the
reference, a state whose settings are corrupted is refused with a safe torque from the
measurement, and a covariance whose correlations died out to subnormal numbers is stepped as
zeros (no slow path).
"""

import ctypes
from dataclasses import replace

import numpy as np
import pytest

from hrftc_gen.symbolic import contract as accepted
from hrftc_gen.studies.calibrate import load_threshold
from hrftc_gen.emit.registry import registry
from hrftc_gen.run.scenario import load_scenario
from hrftc_gen.emit.verify import struct_types

OK, RECOVERED, INVALID_SETTING, INPUT_RANGE = 0, 1, -5, -6
SEEDS = range(20)
NOISE = 1e-5  # variance of the measurement noise, as in paper-table2


@pytest.fixture(scope="module")
def api(c_engine, default_config):
    step = next(e for e in registry(default_config) if e.name == "controller_step").controller
    State, Output = struct_types(step)
    lib = c_engine.library
    for name in ("hrftc_init", "hrftc_step", "hrftc_plant_step"):
        getattr(lib, name).restype = ctypes.c_int
    lib.hrftc_init.argtypes = [ctypes.c_void_p, ctypes.c_void_p] + [ctypes.c_double] * 5 + [
        ctypes.c_int]
    lib.hrftc_step.argtypes = [ctypes.c_void_p] * 6
    lib.hrftc_plant_step.argtypes = [ctypes.c_void_p] * 4
    return step, State, Output, lib


def _p(array):
    return array.ctypes.data


class Loop:
    """paper-table2's arm, reference and faults under hrftc_step, one sample per call."""

    def __init__(self, api, seed, x0=None, scenario=None):
        self.step, self.State, self.Output, self.lib = api
        self.scenario = scenario or load_scenario("paper-table2")
        self.rng = np.random.default_rng(seed)
        self.k = 0
        self.x = np.array(self.scenario.x0 if x0 is None else x0, dtype=float)
        self.state, self.out = self.State(), self.Output()
        t = np.arange(int(round(self.scenario.duration / 1e-3)) + 2) * 1e-3
        self.refs = [np.ascontiguousarray(r) for r in self.scenario.reference.evaluate(t)]
        self.losses = np.ascontiguousarray(self.scenario.losses(t))
        self.noise = np.sqrt(NOISE) * self.rng.standard_normal((t.size, 6))

    def init(self, P0=10.0, Q0=1e-10, R0=0.01):
        y0 = np.ascontiguousarray(self.measure())
        return self.lib.hrftc_init(ctypes.byref(self.state), _p(y0), P0, Q0, R0,
                                   load_threshold(), 2.0, 0)

    def measure(self):
        return self.x + self.noise[self.k]

    def run(self, samples):
        """``samples`` steps: statuses, torques and |θ − θd| (max over joints) after each."""
        status, tau, error = np.zeros(samples, int), np.zeros((samples, 3)), np.zeros(samples)
        step, plant, state, out = (self.lib.hrftc_step, self.lib.hrftc_plant_step,
                                   ctypes.byref(self.state), ctypes.byref(self.out))
        size = self.refs[0].itemsize * 3
        x, x_next, applied = self.x, np.zeros(6), np.zeros(3)
        for i in range(samples):
            k = self.k + i
            y = x + self.noise[k]
            status[i] = step(state, _p(y), *(_p(r) + k * size for r in self.refs), out)
            applied[:] = self.out.tau
            assert plant(_p(x), _p(applied), _p(self.losses) + k * size, _p(x_next)) == OK
            x, x_next = x_next, x
            tau[i] = applied
            error[i] = np.abs(x[:3] - self.refs[0][k + 1]).max()
        self.x, self.k = x.copy(), self.k + samples
        return status, tau, error

    def field(self, name):
        return np.ctypeslib.as_array(getattr(self.state, name))


def test_init_refuses_settings_the_maths_cannot_honour(api):
    """Q0 is also the losses' random-walk variance: from 1 on no fault is ever detected and the
    arm falls (the issue's Q0 = 1e6); a measurement noise of 1e4 rad² lets the arm wander; P0,
    Q0, R0 of 1e-16 (or 1e-300) overflow the filter's statistics."""
    _, State, _, lib = api
    x0 = np.zeros(6)
    for P0, Q0, R0 in ((10, 1e6, 0.01), (10, 1e-2, 0.01), (10, 1e-10, 1e4),
                       (1e-16, 1e-16, 1e-16), (1e-300, 1e-300, 1e-300)):
        state = State()
        ctypes.memset(ctypes.byref(state), 0xA5, ctypes.sizeof(state))
        before = bytes(state)
        assert lib.hrftc_init(ctypes.byref(state), _p(x0), P0, Q0, R0, 0.04, 2.0, 0) == (
            INVALID_SETTING), (P0, Q0, R0)
        assert bytes(state) == before


@pytest.mark.parametrize("P0, Q0, R0", [
    (10.0, accepted.INITIAL_PROCESS_NOISE.high, 0.01),  # the Q0 = 1e6, at its bound
    (accepted.INITIAL_COVARIANCE.low,) * 3,  # the 1e-16, at the bound
    (accepted.INITIAL_COVARIANCE.high, accepted.INITIAL_PROCESS_NOISE.high,
     accepted.INITIAL_MEASUREMENT_NOISE.high)])
def test_the_extreme_accepted_settings_hold_the_arm(api, P0, Q0, R0):
    """From the reference, every seed: each call accepted, the arm within 0.1 rad of the
    reference, and the three faults of paper-table2 (shifted to 2.5, 3.5, 5.5 s) detected."""
    base = load_scenario("paper-table2")
    shifted = replace(base, faults=tuple(replace(f, time=f.time - 0.5) for f in base.faults))
    theta_d, omega_d, _ = base.reference.evaluate([0.0])
    for seed in SEEDS:
        loop = Loop(api, seed, np.r_[theta_d[0], omega_d[0]], shifted)
        assert loop.init(P0, Q0, R0) == OK
        status, tau, error = loop.run(6000)
        assert np.all(status == OK), (seed, set(status))
        assert error.max() < 0.1, (seed, error.max())


CORRUPTIONS = {
    "a NaN in P": lambda loop: loop.field("P").__setitem__(40, np.nan),
    "P slightly indefinite": lambda loop: _indefinite(loop.field("P")),
    "x_hat[0] = 9999 (in range)": lambda loop: loop.field("x_hat").__setitem__(0, 9999.0),
    "x_hat[0] = 1e4 (its bound)": lambda loop: loop.field("x_hat").__setitem__(0, 1e4),
    "every memory entry at 1e12 (its bound)": lambda loop: loop.field("stats").__setitem__(
        slice(None), 1e12),
}


def _indefinite(P):
    """P(0,1) = P(1,0) = 1.01 sqrt(P00 P11): every entry in range, P no longer positive
    definite."""
    P[9] = P[1] = 1.01 * np.sqrt(P[0] * P[10])


@pytest.mark.parametrize("seed", SEEDS)
def test_a_corrupted_state_is_recovered_and_the_arm_kept(api, seed):
    """At 6.5 s, the three losses diagnosed and compensated, the state is corrupted: the call
    returns HRFTC_RECOVERED at once (status >= 0, finite torque, not zero), counts one reset,
    and the arm is back within 0.1 rad of the reference within 1 s and stays there (in fact it
    never leaves). The diagnosis survives: the FTC law keeps compensating."""
    loop = Loop(api, seed)
    assert loop.init() == OK
    status, _, _ = loop.run(6500)
    assert np.all(status == OK)
    converged = (loop.State.from_buffer_copy(loop.state), loop.x.copy(), loop.k)
    for name, corrupt in CORRUPTIONS.items():
        state, x, k = converged
        ctypes.memmove(ctypes.byref(loop.state), ctypes.byref(state), ctypes.sizeof(state))
        loop.x, loop.k = x.copy(), k
        corrupt(loop)
        status, tau, error = loop.run(1500)
        back = np.all(status[:20] >= 0) and np.all(np.isfinite(tau)) and np.all(
            np.any(tau != 0, axis=1))
        assert back, (name, status[:5])
        recovered = np.flatnonzero(status == RECOVERED)
        assert recovered.size == 1 and recovered[0] < 20, (name, status[:20])
        assert np.all(status[status != RECOVERED] == OK) and loop.state.resets == 1, name
        assert error[1000:].max() < 0.1 and error.max() < 1.0, (name, error.max())
        assert loop.out.phi1[0] == 0.0, name  # still on the fault-tolerant law


def test_a_corrupted_setting_is_refused_with_the_safe_torque_of_the_measurement(api):
    loop = Loop(api, 0)
    assert loop.init() == OK
    loop.run(500)
    loop.field("law")[0] = 7.0  # not a law: the caller's setting, never guessed
    before = bytes(loop.state)[:loop.State.rejections.offset]
    status, tau, _ = loop.run(3)
    assert np.all(status == INPUT_RANGE) and loop.state.rejections == 3
    assert bytes(loop.state)[:loop.State.rejections.offset] == before
    assert np.all(np.isfinite(tau)) and np.all(tau[:, 1:] != 0)


def test_subnormal_correlations_are_stepped_as_zeros(api, c_engine):
    """A covariance whose off-diagonal entries died out to 1e-310 (in range, subnormal): the
    step runs as on exact zeros, bit for bit (no subnormal arithmetic, so no slow path)."""
    step, State, Output, lib = api
    results = []
    for tiny in (1e-310, 0.0):
        loop = Loop(api, 3)
        assert loop.init() == OK
        loop.run(300)
        P = loop.field("P")
        for i in range(6):
            for j in range(6):
                if i != j:
                    P[i + 9 * j] = tiny
        loop.run(5)
        results.append(bytes(loop.state))
    assert results[0] == results[1]


@pytest.mark.parametrize("corrupt", ["Q0 of start NaN", "threshold 0", "never initialised"])
def test_an_unrecoverable_state_still_holds_the_arm_up(api, corrupt):
    """Settings unreadable (or a struct never initialised): rejected, and the safe torque is the
    gravity compensation at the measured angles, not zero (a corrupted Q0 once gave zero:
    the default put in its place was outside Q0's own range)."""
    loop = Loop(api, 1)
    assert loop.init() == OK
    loop.run(200)
    if corrupt == "Q0 of start NaN":
        loop.field("start")[1] = np.nan
    elif corrupt == "threshold 0":
        loop.field("threshold")[0] = 0.0
    else:
        ctypes.memset(ctypes.byref(loop.state), 0, ctypes.sizeof(loop.state))
    status, tau, _ = loop.run(3)
    assert np.all(status < 0) and loop.state.rejections == 3
    assert np.all(np.isfinite(tau)) and np.all(np.abs(tau[:, 1:]) > 1e-4), tau


def test_the_least_threshold_is_positive_in_single_precision():
    """1e-300 rounded to 0.0f, so a float build accepted a threshold of 0."""
    assert np.float32(accepted.THRESHOLD.low) > 0
