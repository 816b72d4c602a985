"""Simulations: the arm with its true noise and faults, the filter on its measurements, the
detector on the filter's loss estimates, and what a run writes.

Estimation only (``--controller feedforward``): the arm is driven open loop by the healthy
inverse-dynamics torque of the reference, τ = D(θd) θ̈d + C(θd, θ̇d) θ̇d + g(θd).
Closed loop (``--controller hrftc|hinf|ntsm-ftc|smc-ftc``): the generated controller step
(:mod:`hrftc_gen.controller`) is called once per sample on y(k) and returns τ(k).

Timing: x(k+1) = plant_step(x(k), τ(k), ρ(k)) + w(k), y(k) = x(k) + v(k) (then the scenario's
sensor glitches); the filter's step k takes τ(k−1) and y(k) and returns the estimate of x(k).
"""

from __future__ import annotations

import functools
import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .backends import EvaluationError
from .batch import BatchEngine
from .config import GeneratorConfig
from .control import LAWS, ControlLaws
from .controller import LOG_OUTPUTS, ControllerStep
from .estimation import VARIANTS, filter_step
from .files import check_replaceable, replace_folder
from .model import N_JOINTS, N_STATES
from .scenario import Reference, Scenario, glitched_noise, sensor_reading

ESTIMATORS = tuple(VARIANTS)
CONTROLLERS = ("feedforward",) + LAWS
#: Estimators a closed loop can run: those that estimate the losses.
CLOSED_LOOP_ESTIMATORS = tuple(name for name, o in VARIANTS.items() if o.joint)


@dataclass
class Truth:
    t: np.ndarray          # (N+1,)
    x: np.ndarray          # (N+1, 6) true state
    y: np.ndarray          # (N+1, 6) measurement as delivered (NaN: a dropout)
    tau: np.ndarray        # (N+1, 3) applied torque (τ(N) unused)
    rho: np.ndarray        # (N+1, 3) true loss
    theta_ref: np.ndarray  # (N+1, 3)
    process: np.ndarray    # (N+1,) true Q / I
    measurement: np.ndarray  # (N+1,) true R / I
    status: int = 0        # the step's status that stopped a batch run (0: it ran through)


@dataclass
class Estimates:
    """The filter's outputs at every sample k = 0..N (k = 0 is its initial state)."""

    x_hat: np.ndarray   # (N+1, n)
    P: np.ndarray       # (N+1, n, n)
    Q_hat: np.ndarray   # (N+1, n, n)
    R_hat: np.ndarray   # (N+1, 6, 6)
    nis: np.ndarray     # (N+1,), nan at k = 0
    guards: np.ndarray  # (N+1, 2) Cholesky pivots raised (P, Pyy)
    jumps: np.ndarray   # (N+1, 3) loss jumps accepted
    gated: np.ndarray   # (N+1, 6) per channel: 0 used, 1 gated, 2 not delivered
    residual: np.ndarray  # (N+1, 3) the detector's residual (zeros without ρ̂)


def noise_draws(steps: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Standard normal draws for w(0..N−1) and v(0..N), from the run's seed only."""
    rng = np.random.default_rng(seed)
    return rng.standard_normal((steps, N_STATES)), rng.standard_normal((steps + 1, N_STATES))


def feedforward_torque(arm, reference: Reference, t: np.ndarray) -> np.ndarray:
    """τ(k) = D(θd) θ̈d + C(θd, θ̇d) θ̇d + g(θd) of ``reference``, (N+1, 3): the arm's
    inverse dynamics mapped over the samples (the bits of the generated C's, call by call)."""
    theta_d, omega_d, alpha_d = reference.evaluate(t)
    return np.asarray(arm.inverse_dynamics.map(len(t))(theta_d.T, omega_d.T, alpha_d.T)).T


def simulate_open_loop(engine, config: GeneratorConfig, scenario: Scenario) -> Truth:
    """The arm under the feed-forward torque of the scenario's reference, with the true noise
    drawn from the scenario's seed."""
    t, rho, q, r, w, v = _true_signals(scenario, config.discretisation.Te)
    steps = len(t) - 1
    theta_d = scenario.reference.evaluate(t)[0]
    tau = feedforward_torque(config.plant(), scenario.reference, t)
    x = np.empty((steps + 1, N_STATES))
    y = np.empty((steps + 1, N_STATES))
    x[0] = scenario.x0
    y[0] = x[0] + v[0]  # recorded; the filter starts from its own x̂0 and takes y(1) first
    last = np.full(N_STATES, np.nan)  # what the filter was delivered last
    for k in range(steps):
        x[k + 1] = engine.evaluate("plant_step", x[k], tau[k], rho[k])[0] + w[k]
        y[k + 1] = last = sensor_reading(last, x[k + 1], v[k + 1])
    return Truth(t, x, y, tau, rho, theta_d, q, r)


def initial_filter_state(scenario: Scenario, n: int, n_stats: int) -> list[np.ndarray]:
    x_hat = np.zeros(n)
    x_hat[:N_STATES] = scenario.filter.x0
    eye = np.eye(n)
    return [x_hat, (scenario.filter.P0 * eye).ravel(order="F"),
            (scenario.filter.Q0 * eye).ravel(order="F"),
            (scenario.filter.R0 * np.eye(N_STATES)).ravel(order="F"), np.zeros(n_stats),
            np.zeros(1)]


def run_filter(engine, config: GeneratorConfig, estimator: str, scenario: Scenario,
               truth: Truth) -> Estimates:
    step = filter_step(config.plant(), estimator, config.filter)
    n, steps = step.n, len(truth.t) - 1
    state = initial_filter_state(scenario, n, step.n_stats)
    x_hat, P, Q, R = (np.empty((steps + 1, *shape)) for shape in ((n,), (n, n), (n, n), (6, 6)))
    nis, guards, jumps = np.full(steps + 1, np.nan), np.zeros((steps + 1, 2)), np.zeros((steps + 1, 3))
    gated = np.zeros((steps + 1, N_STATES))
    residual = np.full((steps + 1, N_JOINTS), -np.inf)  # k = 0: no residual yet

    def record(k, s):
        x_hat[k] = s[0]
        P[k] = s[1].reshape(n, n, order="F")
        Q[k] = s[2].reshape(n, n, order="F")
        R[k] = s[3].reshape(6, 6, order="F")

    record(0, state)
    name = step.name
    for k in range(1, steps + 1):
        out = engine.evaluate(name, *state, truth.tau[k - 1], truth.y[k])
        state = out[:6]
        record(k, state)
        nis[k] = out[6][0]
        guards[k] = out[7]
        jumps[k] = out[8]
        gated[k] = out[9]
        residual[k] = out[10]
    return Estimates(x_hat, P, Q, R, nis, guards, jumps, gated, residual)


def run_estimation(engine, config: GeneratorConfig, scenario: Scenario, estimator: str, *,
                   backend: str, threshold: float) -> tuple[Truth, Estimates, dict]:
    """An estimation-only run of ``scenario``: the arm, the filter, and the run's summary (in
    the batch engine's C loop when ``engine`` is one)."""
    if isinstance(engine, BatchEngine):
        truth, estimates = batch_estimations(engine, config, [scenario], estimator)[0]
    else:
        engine = getattr(engine, "backend", engine)
        truth = simulate_open_loop(engine, config, scenario)
        estimates = run_filter(engine, config, estimator, scenario, truth)
    summary = summarize(scenario, truth, estimates, backend=backend, controller="feedforward",
                        estimator=estimator, threshold=threshold)
    return truth, estimates, summary


def _true_signals(scenario: Scenario, Te: float):
    """Time, losses, noise levels, the process noise w(0..N−1) and the measurement noise
    v(0..N) with the scenario's sensor glitches of a run (as every path draws them)."""
    steps = int(round(scenario.duration / Te))
    t = np.arange(steps + 1) * Te
    q, r = scenario.noise_levels(t)
    w, v = noise_draws(steps, scenario.seed)
    v = glitched_noise(scenario.sensors, t, np.sqrt(r)[:, None] * v)
    return t, scenario.losses(t), q, r, np.sqrt(q[:-1])[:, None] * w, v


def _filter_estimates(step, scenario: Scenario, states: np.ndarray, outputs: dict) -> Estimates:
    """Estimates from a filter's flat states after steps 1..N and its other outputs."""
    n = step.n
    start = np.concatenate(initial_filter_state(scenario, n, step.n_stats))
    states = np.vstack([start, states])
    sizes = np.cumsum([0, n, n * n, n * n, 36])
    x_hat = states[:, :n]
    P, Q, R = (states[:, sizes[i]:sizes[i + 1]].reshape(-1, *shape).transpose(0, 2, 1)
               for i, shape in ((1, (n, n)), (2, (n, n)), (3, (6, 6))))
    def padded(name, fill):
        value = outputs[name]
        return np.vstack([np.full((1, value.shape[1]), fill), value])
    return Estimates(x_hat, P, Q, R, padded("nis", np.nan)[:, 0], padded("guards", 0.0),
                     padded("jumps", 0.0), padded("gated", 0.0), padded("residual", -np.inf))


def _batch_signals(scenarios: list[Scenario], Te: float, who: str):
    """Each run's true signals (:func:`_true_signals`), the time the runs must share, and
    their distinct references with, per run, the index of its own."""
    signals = [_true_signals(s, Te) for s in scenarios]
    t = signals[0][0]
    if any(len(sig[0]) != len(t) for sig in signals):
        raise ValueError(f"{who}: the runs must share one duration")
    references = list(dict.fromkeys(s.reference for s in scenarios))
    return signals, t, references, [references.index(s.reference) for s in scenarios]


def _drive(per_reference: list[np.ndarray], which: list[int]) -> np.ndarray:
    """The batch engine's drive: one array shared by every run when they have one reference,
    else one per run."""
    if len(per_reference) == 1:
        return per_reference[0]
    return np.stack([per_reference[i] for i in which])


def _check_runs(runs, scenarios: list[Scenario], step_name: str, stopped: bool) -> None:
    """Raise for the first run whose step refused a sample in the batch engine, unless
    ``stopped`` runs are to be kept (their records NaN from the refused sample on)."""
    for scenario, status in zip(scenarios, runs.status):
        if status != 0 and not stopped:
            raise EvaluationError(f"{scenario.name}: hrftc_{step_name} returned status"
                                  f" {status} in the batch engine")


def batch_estimations(batch: BatchEngine, config: GeneratorConfig, scenarios: list[Scenario],
                      estimator: str, lanes: bool = False, stopped: bool = False
                      ) -> list[tuple[Truth, Estimates]]:
    """Estimation-only runs of ``scenarios`` (same duration) side by side in
    the batch engine: the numbers of :func:`simulate_open_loop` and :func:`run_filter` (to
    rounding with ``lanes``, the vector loop)."""
    arm = config.plant()
    step = filter_step(arm, estimator, config.filter)
    loop, Te = batch.loops[step.name], config.discretisation.Te
    signals, t, references, which = _batch_signals(scenarios, Te, "batch_estimations")
    torques = [feedforward_torque(arm, reference, t) for reference in references]
    angles = [reference.evaluate(t)[0] for reference in references]
    state = np.stack([np.concatenate(initial_filter_state(s, step.n, step.n_stats))
                      for s in scenarios])
    x0 = np.array([s.x0 for s in scenarios], dtype=float)
    rho = np.stack([sig[1][:-1] for sig in signals])
    w = np.stack([sig[4] for sig in signals])
    v = np.stack([sig[5] for sig in signals])
    runs = batch.run(step.name, state, x0, _drive([tau[:-1] for tau in torques], which), rho,
                     w, v[:, 1:], lanes=lanes)
    _check_runs(runs, scenarios, step.name, stopped)
    results = []
    for i, (scenario, (_, losses, q, r, _, _)) in enumerate(zip(scenarios, signals)):
        x = np.vstack([x0[i], runs.x_log[i]])
        y = np.vstack([x0[i] + v[i, 0], runs.y_log[i]])
        truth = Truth(t, x, y, torques[which[i]], losses, angles[which[i]], q, r,
                      int(runs.status[i]))
        results.append((truth, _filter_estimates(step, scenario, runs.state_log[i],
                                                 loop.split_outputs(runs.out_log[i]))))
    return results


@dataclass
class ControllerLog:
    """What the controller step reported at every sample k = 0..N."""

    phi1: np.ndarray        # (N+1,)
    active_law: np.ndarray  # (N+1,)
    alarm: np.ndarray       # (N+1, 3) booleans


@functools.lru_cache(maxsize=8)
def controller_step(config: GeneratorConfig, estimator: str) -> ControllerStep:
    """The controller step of ``estimator`` for ``config`` (built once: the H∞ synthesis and
    the symbolic step take a while, and a config is immutable)."""
    from .registry import CONTROLLER_STEPS
    arm = config.plant()
    return ControllerStep(filter_step(arm, estimator, config.filter),
                          ControlLaws(arm, config.control), CONTROLLER_STEPS[estimator])


def start_controller(engine, step: ControllerStep, scenario: Scenario, law: str,
                     threshold: float) -> np.ndarray:
    """The controller's state at the start of ``scenario``: its filter start and warm-up,
    ``threshold`` and ``law`` (the generated init step)."""
    start = scenario.filter
    (state,) = engine.evaluate(step.init_name, np.asarray(start.x0), [start.P0], [start.Q0],
                               [start.R0], [threshold], [scenario.detector.warmup],
                               [float(LAWS.index(law))])
    return state


class ClosedLoop:
    """The arm and the controller step of ``step`` running ``law``, advanced one sample at a
    time (:meth:`sample`): what a simulation records and what a soak only watches."""

    def __init__(self, engine, step: ControllerStep, scenario: Scenario, law: str,
                 threshold: float):
        self.engine, self.step = engine, step
        self.state = start_controller(engine, step, scenario, law, threshold)
        self.x = np.array(scenario.x0, dtype=float)
        self.y = np.full(N_STATES, np.nan)  # the last reading (none yet)

    def sample(self, references, rho, w, v):
        """One sample: measure x(k) with the measurement noise ``v`` (glitched:
        :func:`~hrftc_gen.scenario.glitched_noise`), run the controller on the reference's
        angle, velocity and acceleration, then move the arm to x(k+1) under the torque with
        losses ``rho`` and process noise ``w`` (None: the last sample, no move). Returns
        (x(k), y(k), the controller's outputs)."""
        x = self.x
        y = self.y = sensor_reading(self.y, x, v)
        out = self.engine.evaluate(self.step.name, self.state, y, *references)
        self.state = out[0]
        if w is not None:
            self.x = self.engine.evaluate("plant_step", x, out[1], rho)[0] + w
        return x, y, out


def simulate_closed_loop(engine, config: GeneratorConfig, scenario: Scenario, law: str,
                         estimator: str, threshold: float
                         ) -> tuple[Truth, Estimates, ControllerLog]:
    """The arm under the controller step of ``estimator`` running ``law``, sample by sample
    (in the batch engine's C loop when ``engine`` is one: the same numbers)."""
    if isinstance(engine, BatchEngine):
        return batch_closed_loops(engine, config, [scenario], law, estimator, threshold)[0]
    engine = getattr(engine, "backend", engine)
    step = controller_step(config, estimator)
    t, rho, q, r, w, v = _true_signals(scenario, config.discretisation.Te)
    steps = len(t) - 1
    theta_d, omega_d, alpha_d = scenario.reference.evaluate(t)
    loop = ClosedLoop(engine, step, scenario, law, threshold)
    x = np.empty((steps + 1, N_STATES))
    y = np.empty((steps + 1, N_STATES))
    tau = np.zeros((steps + 1, N_JOINTS))
    states = np.empty((steps + 1, step.size))
    logs = {name: np.empty((steps + 1, size)) for name, size in LOG_OUTPUTS}
    for k in range(steps + 1):
        x[k], y[k], out = loop.sample((theta_d[k], omega_d[k], alpha_d[k]), rho[k],
                                      w[k] if k < steps else None, v[k])
        states[k], tau[k] = out[0], out[1]
        for (name, _), value in zip(LOG_OUTPUTS, out[2:]):
            logs[name][k] = value
    return _closed_loop_records(step, Truth(t, x, y, tau, rho, theta_d, q, r), states, logs)


def batch_closed_loops(batch: BatchEngine, config: GeneratorConfig, scenarios: list[Scenario],
                       law: str, estimator: str, threshold: float, lanes: bool = False,
                       keep_states: bool = True, stopped: bool = False
                       ) -> list[tuple[Truth, Estimates, ControllerLog]]:
    """:func:`simulate_closed_loop` of ``scenarios`` (one duration) side by side in the batch
    engine: the same bits, or to rounding with ``lanes`` (the vector loop, several times
    faster for many runs). Without ``keep_states`` the estimates hold x̂ alone (P, Q̂, R̂
    are None): a long run's states are the bulk of its logs. With ``stopped``, a run the step
    refused is returned too (``Truth.status``; NaN from the refused sample on) instead of
    raising."""
    step = controller_step(config, estimator)
    signals, t, references, which = _batch_signals(scenarios, config.discretisation.Te,
                                                   "batch_closed_loops")
    drives = [np.hstack(reference.evaluate(t)) for reference in references]
    states = [start_controller(batch.backend, step, s, law, threshold) for s in scenarios]
    rho = np.stack([sig[1] for sig in signals])
    w = np.stack([np.vstack([sig[4], np.zeros((1, N_STATES))]) for sig in signals])
    v = np.stack([sig[5] for sig in signals])
    runs = batch.run(step.name, np.stack(states), np.array([s.x0 for s in scenarios], dtype=float),
                     _drive(drives, which), rho, w, v, state_log=keep_states, lanes=lanes)
    _check_runs(runs, scenarios, step.name, stopped)
    results = []
    for i, (_, losses, q, r, _, _) in enumerate(signals):
        outputs = batch.loops[step.name].split_outputs(runs.out_log[i])
        truth = Truth(t, runs.x_log[i], runs.y_log[i], outputs["tau"], losses,
                      drives[which[i]][:, :N_JOINTS], q, r, int(runs.status[i]))
        results.append(_closed_loop_records(step, truth,
                                            runs.state_log[i] if keep_states else None,
                                            {name: outputs[name] for name, _ in LOG_OUTPUTS}))
    return results


def _closed_loop_records(step: ControllerStep, truth: Truth, states: np.ndarray | None,
                         logs: dict) -> tuple[Truth, Estimates, ControllerLog]:
    """The records of a closed loop from the step's logs and, where kept, its states (P, Q̂,
    R̂ are None without them)."""
    parts, n = step.offsets(), step.filter.n

    def matrices(name, size):
        return (None if states is None
                else states[:, parts[name]].reshape(-1, size, size).transpose(0, 2, 1))

    estimates = Estimates(
        np.hstack([logs["x_hat"], logs["rho_hat"]]), matrices("P", n), matrices("Q_hat", n),
        matrices("R_hat", N_STATES), logs["nis"][:, 0], logs["guards"], logs["jumps"],
        logs["gated"], logs["residual"])
    return truth, estimates, ControllerLog(logs["phi1"][:, 0], logs["active_law"][:, 0],
                                           logs["alarm"] > 0.5)


def run_closed_loop(engine, config: GeneratorConfig, scenario: Scenario, law: str,
                    estimator: str, *, backend: str, threshold: float
                    ) -> tuple[Truth, Estimates, ControllerLog, dict]:
    """A closed-loop run of ``scenario`` and its summary (with the control figures)."""
    truth, estimates, log = simulate_closed_loop(engine, config, scenario, law, estimator,
                                                 threshold)
    summary = summarize(scenario, truth, estimates, backend=backend, controller=law,
                        estimator=estimator, threshold=threshold, alarm=log.alarm)
    summary["control"] = control_summary(scenario, truth, log)
    return truth, estimates, log, summary


# -- detection and the summary --------------------------------------------------------------


def alarms(estimates: Estimates, t: np.ndarray, threshold: float, warmup: float) -> np.ndarray:
    """Per-actuator alarm at every sample: the residual above ``threshold`` after ``warmup``.

    The residual of actuator j is the filter's lower confidence bound of its loss (the
    filter's ``residual`` output); a loss is positive, so only the upper side alarms. (N+1, 3)
    booleans; all False for filters without ρ̂.
    """
    if estimates.x_hat.shape[1] <= N_STATES:
        return np.zeros((len(t), N_JOINTS), dtype=bool)
    return (estimates.residual > threshold) & (t[:, None] >= warmup - 1e-12)


def positive_definite(stack: np.ndarray) -> np.ndarray:
    """Per matrix of (N, n, n): symmetric to rounding and all eigenvalues > 0."""
    symmetric = np.all(np.abs(stack - stack.transpose(0, 2, 1))
                       <= 1e-9 * np.abs(stack).max(axis=(1, 2), keepdims=True), axis=(1, 2))
    return symmetric & (np.linalg.eigvalsh(0.5 * (stack + stack.transpose(0, 2, 1))).min(axis=1) > 0)


def settled_from(t: np.ndarray, ok: np.ndarray) -> float | None:
    """The earliest time from which ``ok`` holds at every later sample (None: not at the end)."""
    bad = np.flatnonzero(~ok)
    if not bad.size:
        return float(t[0])
    return float(t[bad[-1] + 1]) if bad[-1] + 1 < len(t) else None


def noise_phase_table(scenario: Scenario, t: np.ndarray, position_error: np.ndarray,
                      inside: np.ndarray) -> list[dict]:
    """Per phase of the true noise: the position error's RMS and the share of samples within
    3σ of the measurement noise, from 0.2 s after the phase began (first phase: from 2 s)."""
    starts = sorted(p.start for p in scenario.noise)
    rows = []
    for i, start in enumerate(starts):
        stop = starts[i + 1] if i + 1 < len(starts) else np.inf
        window = (t >= max(start + 0.2, 2.0 if i == 0 else 0.0)) & (t < stop)
        if not window.any():
            continue
        rows.append({"start": start, "end": None if np.isinf(stop) else stop,
                     "position_rms": [float(v) for v in
                                      np.sqrt(np.mean(position_error[window] ** 2, axis=0))],
                     "fraction_within_3sigma": float(np.mean(inside[window]))})
    return rows


def actuator_outcomes(scenario: Scenario, t: np.ndarray, alarm: np.ndarray,
                      x_hat: np.ndarray) -> list[tuple]:
    """Per actuator: (its first fault or None, the time of the first alarm at or after it or
    None, the mean of ρ̂j over the last second or None without ρ̂, false alarm: an alarm
    before the fault, or on a healthy actuator) — summary.json's fields, unrounded."""
    joint = x_hat.shape[1] > N_STATES
    last_second = t >= t[-1] - 1.0 + 1e-12
    outcomes = []
    for j in range(N_JOINTS):
        fault = scenario.fault_of(j + 1)
        onset = fault.time if fault else np.inf
        after = np.flatnonzero(alarm[:, j] & (t >= onset - 1e-12))
        before = alarm[:, j] & (t < onset - 1e-12)
        outcomes.append((fault, float(t[after[0]]) if fault and after.size else None,
                         float(np.mean(x_hat[last_second, N_STATES + j])) if joint else None,
                         bool(before.any() or (not fault and alarm[:, j].any()))))
    return outcomes


def summarize(scenario: Scenario, truth: Truth, estimates: Estimates, *, backend: str,
              controller: str, estimator: str, threshold: float,
              alarm: np.ndarray | None = None) -> dict:
    """The run's summary.json; ``alarm`` (N+1, 3) is the controller's own, when it has one."""
    t = truth.t
    if alarm is None:
        alarm = alarms(estimates, t, threshold, scenario.detector.warmup)
    actuators = []
    for j, (fault, detected, estimate, false_alarm) in enumerate(
            actuator_outcomes(scenario, t, alarm, estimates.x_hat)):
        actuators.append({
            "index": j + 1,
            "fault_time": fault.time if fault else None,
            "fault_loss": fault.loss if fault else None,
            "detected_time": round(detected, 9) if detected is not None else None,
            "detection_delay": (round(detected - fault.time, 9) if detected is not None
                                else None),
            "estimated_loss": estimate,
            "false_alarm": false_alarm,
        })
    first_fault = min((f.time for f in scenario.faults), default=t[-1] + 1.0)
    error = truth.x[:, :N_JOINTS] - truth.theta_ref
    pre = (t >= scenario.detector.warmup) & (t < first_fault)
    post = t >= first_fault

    def rms(mask):
        return float(np.sqrt(np.mean(error[mask] ** 2))) if mask.any() else None

    position_error = estimates.x_hat[:, :N_JOINTS] - truth.x[:, :N_JOINTS]
    sigma_v = np.sqrt(truth.measurement)
    inside = np.all(np.abs(position_error) <= 3 * sigma_v[:, None], axis=1)
    settled = t >= 2.0
    window = min(len(t), max(1, int(round(0.1 / (t[1] - t[0])))))
    kernel = np.ones(window) / window
    moving_rms = np.sqrt(np.stack([np.convolve(position_error[:, j] ** 2, kernel, "same")
                                   for j in range(N_JOINTS)], axis=1))
    rms_inside = np.all(moving_rms <= 3 * sigma_v[:, None], axis=1)
    finite = bool(np.all(np.isfinite(estimates.x_hat)) and np.all(np.isfinite(estimates.P)))
    return {
        "scenario": scenario.name,
        "backend": backend,
        "controller": controller,
        "estimator": estimator,
        "seed": scenario.seed,
        "threshold": threshold,
        "warmup": scenario.detector.warmup,
        "actuators": actuators,
        "tracking_rms": {"pre_fault": rms(pre), "post_fault": rms(post)},
        "max_abs_tau": [float(v) for v in np.abs(truth.tau[:-1]).max(axis=0)],
        # null, not NaN (which is not JSON), for a run that ends before 2 s
        "estimation": {
            "position_rms_after_2s": [float(v) for v in
                                      np.sqrt(np.mean(position_error[settled] ** 2, axis=0))]
            if settled.any() else None,
            "velocity_rms_after_2s": [float(v) for v in np.sqrt(np.mean(
                (estimates.x_hat[settled, N_JOINTS:N_STATES] - truth.x[settled, N_JOINTS:]) ** 2,
                axis=0))] if settled.any() else None,
            "fraction_within_3sigma_after_2s": float(np.mean(inside[settled]))
            if settled.any() else None,
            "within_3sigma_from": settled_from(t, inside),
            "moving_rms_within_3sigma_from": settled_from(t, rms_inside),
            "nis_mean_after_2s": float(np.nanmean(estimates.nis[settled]))
            if np.isfinite(estimates.nis[settled]).any() else None,
            "noise_phases": noise_phase_table(scenario, t, position_error, inside),
        },
        "health": {
            "finite": finite,
            "P_positive_definite": bool(finite and positive_definite(estimates.P).all()),
            "Q_hat_positive_definite": bool(finite and positive_definite(estimates.Q_hat).all()),
            "R_hat_positive_definite": bool(finite and positive_definite(estimates.R_hat).all()),
            "guards": {"cholesky_P": int(estimates.guards[:, 0].sum()),
                       "cholesky_Pyy": int(estimates.guards[:, 1].sum())},
            # Per measurement channel θ1..θ3, ω1..ω3: samples the innovation gate left out,
            # samples the sensor delivered nothing.
            "gated": [int(v) for v in np.sum(estimates.gated == 1, axis=0)],
            "not_delivered": [int(v) for v in np.sum(estimates.gated == 2, axis=0)],
            "loss_jumps": [[round(float(v), 9) for v in t[np.flatnonzero(estimates.jumps[:, j])]]
                           for j in range(N_JOINTS)],
        },
    }


RECOVERY_BOUND = 0.01  # rad: the issue's |e| bound
RECOVERY_WINDOW = 0.1  # s: trailing RMS window of the error
RECOVERY_HOLD = 0.2    # s: the error must stay recovered this long


def trailing_rms(values: np.ndarray, window: int) -> np.ndarray:
    """RMS of the last ``window`` samples at every sample (fewer at the start)."""
    squares = np.concatenate([[0.0], np.cumsum(values ** 2)])
    k = np.arange(1, len(values) + 1)
    lo = np.maximum(0, k - window)
    return np.sqrt((squares[k] - squares[lo]) / (k - lo))


def control_summary(scenario: Scenario, truth: Truth, log: ControllerLog) -> dict:
    """Tracking, recovery and effort figures of a closed-loop run (issue 4's table).

    Per fault: the RMS of the tracking error e = θ − θd over all joints in the second after it;
    the recovery time, from the fault until the faulted joint's 100 ms trailing RMS error is
    back below max(0.01 rad, 1.5 × the median of that trailing RMS over the run after the
    warm-up) and stays there for 0.2 s (the process noise of the paper's scenarios alone keeps
    |e| above 0.01 rad most of the time, so the bound is the larger of the two: the fault's
    transient is over when the error is back to the joint's usual level); the effort ∫‖τ‖² dt
    in that second. Over the run after the warm-up: RMS error, effort, the least φ1, and the instants
    the switch left or regained the H∞ law.
    """
    t, Te = truth.t, truth.t[1] - truth.t[0]
    error = truth.x[:, :N_JOINTS] - truth.theta_ref
    effort = np.sum(truth.tau ** 2, axis=1)
    window, hold = int(round(RECOVERY_WINDOW / Te)), int(round(RECOVERY_HOLD / Te))
    after_warmup = t >= scenario.detector.warmup - 1e-12
    faults = []
    for fault in sorted(scenario.faults, key=lambda f: f.time):
        j = fault.actuator - 1
        second = (t >= fault.time - 1e-12) & (t < fault.time + 1.0 - 1e-12)
        level = trailing_rms(error[:, j], window)
        bound = max(RECOVERY_BOUND, 1.5 * float(np.median(level[after_warmup])))
        ok = level <= bound
        recovery = None
        for k in np.flatnonzero(ok & (t >= fault.time - 1e-12)):
            if ok[k:k + hold].all() and k + hold <= len(t):
                recovery = round(float(t[k] - fault.time), 9)
                break
        faults.append({
            "actuator": fault.actuator, "time": fault.time, "loss": fault.loss,
            "tracking_rms_next_second": float(np.sqrt(np.mean(error[second] ** 2))),
            "recovery_bound": bound, "recovery_time": recovery,
            "effort_next_second": float(np.sum(effort[second]) * Te),
        })
    leaves = np.flatnonzero((log.phi1[1:] < 1.0) & (log.phi1[:-1] >= 1.0)) + 1
    returns = np.flatnonzero((log.phi1[1:] >= 1.0) & (log.phi1[:-1] < 1.0)) + 1
    warm = after_warmup.any()  # else null, not NaN: a run that ends in its warm-up
    return {
        "faults": faults,
        "tracking_rms_after_warmup": float(np.sqrt(np.mean(error[after_warmup] ** 2)))
        if warm else None,
        "effort_after_warmup": float(np.sum(effort[after_warmup]) * Te),
        "phi1_min_after_warmup": float(log.phi1[after_warmup].min()) if warm else None,
        "switch_to_ftc": [round(float(v), 9) for v in t[leaves]],
        "switch_to_hinf": [round(float(v), 9) for v in t[returns]],
    }


# -- output ---------------------------------------------------------------------------------


def trajectory_csv(truth: Truth, estimates: Estimates, alarm: np.ndarray,
                   phi1: np.ndarray | None = None) -> bytes:
    n = estimates.x_hat.shape[1]
    names = (["time"] + [f"x{i + 1}" for i in range(N_STATES)]
             + [f"x{i + 1}_hat" for i in range(N_STATES)]
             + [f"rho{j + 1}" for j in range(N_JOINTS)] + [f"rho{j + 1}_hat" for j in range(N_JOINTS)]
             + [f"theta{j + 1}_ref" for j in range(N_JOINTS)] + [f"tau{j + 1}" for j in range(N_JOINTS)]
             + ["phi1"] + [f"alarm{j + 1}" for j in range(N_JOINTS)])
    rho_hat = (estimates.x_hat[:, N_STATES:] if n > N_STATES
               else np.full((len(truth.t), N_JOINTS), np.nan))
    if phi1 is None:  # no switch in open loop: the nominal law's weight is 1
        phi1 = np.ones(len(truth.t))
    table = np.hstack([truth.t[:, None], truth.x, estimates.x_hat[:, :N_STATES], truth.rho, rho_hat,
                       truth.theta_ref, truth.tau, phi1[:, None], alarm.astype(float)])
    buffer = io.StringIO()
    np.savetxt(buffer, table, delimiter=",", header=",".join(names), comments="", fmt="%.12g")
    return buffer.getvalue().encode()


#: What a run writes into its folder: anything else there is someone else's, never deleted.
RUN_FILES = ("trajectory.csv", "summary.json")


def _is_run_folder(path: Path) -> bool:
    """A folder ``simulate`` wrote: its summary.json one of ours (an object naming the
    scenario, backend, controller and actuators: not merely a file mentioning "scenario"),
    and nothing beside the run's own files and figures."""
    try:
        summary = json.loads((path / "summary.json").read_text())
        files = [p.relative_to(path) for p in path.rglob("*") if not p.is_dir()]
    except (OSError, ValueError, TypeError):
        return False
    ours = (isinstance(summary, dict) and isinstance(summary.get("scenario"), str)
            and all(key in summary for key in ("backend", "controller", "actuators")))
    return ours and all(str(f) in RUN_FILES or (len(f.parts) == 2 and f.parts[0] == "figures"
                                                and f.suffix == ".png") for f in files)


def check_run_folder(out_dir: str | Path) -> None:
    """Fail before a run, not after it, when its output folder may not be replaced."""
    check_replaceable(Path(out_dir), _is_run_folder, "a simulation output folder")


def write_run(out_dir: str | Path, truth: Truth, estimates: Estimates, summary: dict,
              plots: bool, log: ControllerLog | None = None,
              comparisons: dict[str, Truth] | None = None) -> Path:
    """Write trajectory.csv, summary.json and figures/*.png, all or nothing.

    ``log`` is a closed loop's controller log; ``comparisons`` the same scenario under the other
    laws, by name, for the figures that set them side by side."""
    alarm = (log.alarm if log is not None
             else alarms(estimates, truth.t, summary["threshold"], summary["warmup"]))
    files = {"trajectory.csv": trajectory_csv(truth, estimates, alarm,
                                              None if log is None else log.phi1),
             "summary.json": (json.dumps(summary, indent=2) + "\n").encode()}
    if plots:
        from .figures import control_figures, estimation_figures
        figures = estimation_figures(truth, estimates, summary, alarm)
        if log is not None:
            figures.update(control_figures(truth, log, summary, comparisons or {}))
        for name, png in figures.items():
            files[f"figures/{name}"] = png
    return replace_folder(files, out_dir, _is_run_folder, "a simulation output folder")
