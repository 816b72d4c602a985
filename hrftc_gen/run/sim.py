"""Simulations: the arm with its true noise and faults, the filter on its measurements, the
detector on the filter's loss estimates, and what a run writes.

Estimation only (``--controller feedforward``): the arm is driven open loop by the healthy
inverse-dynamics torque of the reference, τ = D(θd) θ̈d + C(θd, θ̇d) θ̇d + g(θd).
Closed loop (``--controller hrftc|hinf|ntsm-ftc|smc-ftc``): the generated controller step
(:mod:`hrftc_gen.symbolic.controller`) is called once per sample on y(k) and returns τ(k).

Timing: x(k+1) = plant_step(x(k), τ(k), ρ(k)) + w(k), y(k) = x(k) + v(k) (then the scenario's
sensor glitches); the filter's step k takes τ(k−1) and y(k) and returns the estimate of x(k).

Long runs (``simulate``, up to the hour a scenario may last) are advanced in chunks of
:data:`CHUNK_SAMPLES` samples (:func:`open_loop_chunks`, :func:`closed_loop_chunks`): each chunk
is written to trajectory.csv, added to the summary (:class:`RunSummary`) and to the figures'
decimated curves (:class:`Envelope`), then dropped, so a run's memory does not grow with its
length. The numbers are those of the whole run's arrays, bit for bit. A sample the generated C
refuses (an input outside the range of :mod:`hrftc_gen.symbolic.contract`, as an open-loop
arm's angle drifting past 1e4 rad) ends the run there: what was simulated is written, with the
reason.
"""

from __future__ import annotations

import functools
import io
import json
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .backends import EvaluationError
from .batch import BatchEngine
from ..emit.codegen import STATUSES
from ..symbolic.config import GeneratorConfig
from ..symbolic.contract import ANGLE_LIMIT, VELOCITY_LIMIT
from ..symbolic.control import LAWS, ControlLaws
from ..symbolic.controller import ControllerStep
from ..symbolic.estimation import VARIANTS, filter_step
from ..files import check_replaceable, staged_folder
from .scenario import Reference, Scenario, glitched_noise, sensor_reading

ESTIMATORS = tuple(VARIANTS)
CONTROLLERS = ("feedforward",) + LAWS
#: Estimators a closed loop can run: those that estimate the losses.
CLOSED_LOOP_ESTIMATORS = tuple(name for name, o in VARIANTS.items() if o.joint)
#: Samples of a run held in memory at once: with a closed loop's logged controller state
#: (422 numbers a sample with the AJUKF) about 14 MB.
CHUNK_SAMPLES = 4096
#: At most this many points of each curve of a run's figures (:class:`Envelope`).
FIGURE_POINTS = 20_000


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


def feedforward_torque(arm, reference: Reference, t: np.ndarray) -> np.ndarray:
    """τ(k) = D(θd) θ̈d + C(θd, θ̇d) θ̇d + g(θd) of ``reference``, (N+1, 3): the arm's
    inverse dynamics mapped over the samples (the bits of the generated C's, call by call)."""
    theta_d, omega_d, alpha_d = reference.evaluate(t)
    return np.asarray(arm.inverse_dynamics.map(len(t))(theta_d.T, omega_d.T, alpha_d.T)).T


def _arm_sample(engine, x, tau, rho, w, last, v) -> tuple[np.ndarray, np.ndarray]:
    """The open-loop arm's next state from ``x`` under ``tau``, ``rho`` and process noise ``w``,
    and what its sensors deliver of it with noise ``v`` (``last``: their previous reading)."""
    x_next = engine.evaluate("plant_step", x, tau, rho)[0] + w
    return x_next, sensor_reading(last, x_next, v)


def initial_filter_state(scenario: Scenario, n: int, n_stats: int) -> list[np.ndarray]:
    x_hat, nx = np.zeros(n), 2 * scenario.joints
    x_hat[:nx] = scenario.filter.x0
    eye = np.eye(n)
    return [x_hat, (scenario.filter.P0 * eye).ravel(order="F"),
            (scenario.filter.Q0 * eye).ravel(order="F"),
            (scenario.filter.R0 * np.eye(nx)).ravel(order="F"), np.zeros(n_stats),
            np.zeros(1)]


def run_estimation(engine, config: GeneratorConfig, scenario: Scenario, estimator: str, *,
                   backend: str, threshold: float) -> tuple[Truth, Estimates, dict]:
    """An estimation-only run of ``scenario``: the arm, the filter, and the run's summary (in
    the batch engine's C loop when ``engine`` is one)."""
    if isinstance(engine, BatchEngine):
        truth, estimates = batch_estimations(engine, config, [scenario], estimator)[0]
    else:
        chunk = _whole_run(open_loop_chunks(engine, config, scenario, estimator, chunk=None))
        truth, estimates = chunk.truth, chunk.estimates
    summary = summarize(scenario, truth, estimates, backend=backend, controller="feedforward",
                        estimator=estimator, threshold=threshold)
    return truth, estimates, summary


def _steps(scenario: Scenario, Te: float) -> int:
    """Samples of a run after its first: k = 0..N."""
    return int(round(scenario.duration / Te))


def signal_chunks(scenario: Scenario, Te: float, chunk: int | None = None):
    """A run's true signals, ``chunk`` samples at a time (None: all at once): per chunk, its
    first sample's index and, at each of its samples, the time, the losses, the noise levels,
    the process noise w (none at the run's last sample, whose w is never used) and the
    measurement noise v with the scenario's sensor glitches.

    The noise is the seed's standard normal draws for w(0..N−1), then those for v(0..N): two
    generators from the seed, the second advanced past w's draws first, so that every chunking
    draws the same numbers."""
    steps, nx = _steps(scenario, Te), 2 * scenario.joints
    chunk = chunk or steps + 1
    w_draws, v_draws = np.random.default_rng(scenario.seed), np.random.default_rng(scenario.seed)
    for first in range(0, steps, chunk):
        v_draws.standard_normal((min(chunk, steps - first), nx))
    for first in range(0, steps + 1, chunk):
        t = np.arange(first, min(first + chunk, steps + 1)) * Te
        q, r = scenario.noise_levels(t)
        w = w_draws.standard_normal((min(len(t), steps - first), nx))
        v = v_draws.standard_normal((len(t), nx))
        yield (first, t, scenario.losses(t), q, r, np.sqrt(q[:len(w)])[:, None] * w,
               glitched_noise(scenario.sensors, t, np.sqrt(r)[:, None] * v))


def _true_signals(scenario: Scenario, Te: float):
    """Time, losses, noise levels, the process noise w(0..N−1) and the measurement noise
    v(0..N) with the scenario's sensor glitches of a whole run (:func:`signal_chunks`)."""
    return next(signal_chunks(scenario, Te))[1:]


def filter_outputs(joints: int) -> dict[str, int]:
    """A filter step's outputs after its state, in order (the batch engine's names), and their
    sizes on an arm of ``joints``."""
    return {"nis": 1, "guards": 2, "jumps": joints, "gated": 2 * joints, "residual": joints}


def _filter_start(step, scenario: Scenario) -> tuple[np.ndarray, dict]:
    """A filter run's record at k = 0, which no step wrote: its flat initial state, and outputs
    NaN (nis), 0, or −∞ (the residual: none yet)."""
    fills = {"nis": np.nan, "residual": -np.inf}
    return (np.concatenate(initial_filter_state(scenario, step.n, step.n_stats))[None],
            {name: np.full((1, size), fills.get(name, 0.0))
             for name, size in filter_outputs(step.nj).items()})


def _filter_estimates(step, states: np.ndarray, outputs: dict) -> Estimates:
    """Estimates from a filter's flat states at some samples and its other outputs there."""
    n, nx = step.n, step.nx
    sizes = np.cumsum([0, n, n * n, n * n, nx * nx])
    x_hat = states[:, :n]
    P, Q, R = (states[:, sizes[i]:sizes[i + 1]].reshape(-1, *shape).transpose(0, 2, 1)
               for i, shape in ((1, (n, n)), (2, (n, n)), (3, (nx, nx))))
    return Estimates(x_hat, P, Q, R, outputs["nis"][:, 0], outputs["guards"], outputs["jumps"],
                     outputs["gated"], outputs["residual"])


def _with_start(step, scenario: Scenario, states: np.ndarray, outputs: dict) -> Estimates:
    """:func:`_filter_estimates` of a filter's steps 1.. preceded by its record at k = 0."""
    start_state, start_outputs = _filter_start(step, scenario)
    return _filter_estimates(step, np.vstack([start_state, states]),
                             {name: np.vstack([start_outputs[name], outputs[name]])
                              for name in filter_outputs(step.nj)})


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
    the batch engine: the numbers of :func:`open_loop_chunks` call by call (to rounding with
    ``lanes``, the vector loop)."""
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
        results.append((truth, _with_start(step, scenario, runs.state_log[i],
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
    from ..emit.registry import CONTROLLER_STEPS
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
        self.y = np.full(len(scenario.x0), np.nan)  # the last reading (none yet)

    def sample(self, references, rho, w, v):
        """One sample: measure x(k) with the measurement noise ``v`` (glitched:
        :func:`~hrftc_gen.run.scenario.glitched_noise`), run the controller on the reference's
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
    chunk = _whole_run(closed_loop_chunks(engine, config, scenario, law, estimator, threshold,
                                          chunk=None))
    return chunk.truth, chunk.estimates, chunk.log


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
    w = np.stack([np.vstack([sig[4], np.zeros((1, 2 * step.nj))]) for sig in signals])
    v = np.stack([sig[5] for sig in signals])
    runs = batch.run(step.name, np.stack(states), np.array([s.x0 for s in scenarios], dtype=float),
                     _drive(drives, which), rho, w, v, state_log=keep_states, lanes=lanes)
    _check_runs(runs, scenarios, step.name, stopped)
    results = []
    for i, (_, losses, q, r, _, _) in enumerate(signals):
        outputs = batch.loops[step.name].split_outputs(runs.out_log[i])
        truth = Truth(t, runs.x_log[i], runs.y_log[i], outputs["tau"], losses,
                      drives[which[i]][:, :step.nj], q, r, int(runs.status[i]))
        results.append(_closed_loop_records(step, truth,
                                            runs.state_log[i] if keep_states else None,
                                            {name: outputs[name] for name, _ in step.log_outputs}))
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
        matrices("R_hat", step.filter.nx), logs["nis"][:, 0], logs["guards"], logs["jumps"],
        logs["gated"], logs["residual"])
    return truth, estimates, ControllerLog(logs["phi1"][:, 0], logs["active_law"][:, 0],
                                           logs["alarm"] > 0.5)


def run_closed_loop(engine, config: GeneratorConfig, scenario: Scenario, law: str,
                    estimator: str, *, backend: str, threshold: float
                    ) -> tuple[Truth, Estimates, ControllerLog, dict]:
    """A closed-loop run of ``scenario`` and its summary (with the control figures)."""
    truth, estimates, log = simulate_closed_loop(engine, config, scenario, law, estimator,
                                                 threshold)
    summary = summarize(scenario, truth, estimates, log, backend=backend, controller=law,
                        estimator=estimator, threshold=threshold)
    return truth, estimates, log, summary


# -- runs chunk by chunk --------------------------------------------------------------------


@dataclass(frozen=True)
class Stop:
    """Why a run ended before its duration: the generated C refused a call."""

    sample: int          # the first sample not simulated
    status: int          # the call's status
    x: np.ndarray        # the arm's last state
    call: str | None = None  # the entry point that refused (the batch engine does not say)

    def reason(self) -> str:
        """The refusal in words, with the arm's angles and velocities outside the ranges the
        generated C accepts (:mod:`hrftc_gen.symbolic.contract`)."""
        meaning = {status.code: status.doc for status in STATUSES}.get(self.status, "unknown")
        text = f"{self.call or 'a call of the generated C'} returned status {self.status} ({meaning})"
        joints = len(self.x) // 2
        outside = ([f"joint {j + 1}'s angle is {v:.10g} rad, outside ±{ANGLE_LIMIT:g} rad"
                    for j, v in enumerate(self.x[:joints]) if not abs(v) <= ANGLE_LIMIT]
                   + [f"joint {j + 1}'s velocity is {v:.10g} rad/s, outside ±{VELOCITY_LIMIT:g}"
                      " rad/s" for j, v in enumerate(self.x[joints:]) if not abs(v) <= VELOCITY_LIMIT])
        if outside:
            text += "; " + "; ".join(outside) + " (the ranges of hrftc_gen/symbolic/contract.py)"
        return text


@dataclass
class Chunk:
    """Samples first, first + 1, ... of a run: their part of the run's records (``log``: None
    in open loop); ``stop`` on a run's last chunk when the C refused the sample after it."""

    first: int
    truth: Truth
    estimates: Estimates
    log: ControllerLog | None = None
    stop: Stop | None = None


def _whole_run(chunks) -> Chunk:
    """The one chunk of a run simulated at once (``chunk=None``), raising as a call of the C
    does when the run stopped."""
    (chunk,) = chunks
    if chunk.stop is not None:
        raise EvaluationError(chunk.stop.reason())
    return chunk


def _refusal(error: EvaluationError, sample: int, x: np.ndarray) -> Stop:
    """The stop at ``sample`` that an error of the per-call C backend reports (it names the
    entry point and its status), the arm's last state ``x``."""
    named = re.fullmatch(r"(\S+) returned status (-?\d+)", str(error))
    if named is None:
        raise error
    return Stop(sample, int(named[2]), x.copy(), named[1])


def _engines(engine) -> tuple[BatchEngine | None, object]:
    """The batch engine, if ``engine`` is one, and what evaluates single calls."""
    batch = engine if isinstance(engine, BatchEngine) else None
    return batch, getattr(engine, "backend", engine)


def _block_may_start(first: int, v: np.ndarray) -> bool:
    """Whether the batch engine may run a block from a chunk's first sample, whose noise is
    ``v``: a block starts with no previous reading, so a sensor stuck at that sample (+Inf) would
    deliver nothing instead of holding its value; such a chunk runs call by call instead."""
    return first == 0 or not np.isposinf(v).any()


def _logged(runs) -> int:
    """The samples a block of one run logged: all, or those before the C refused one (the
    batch engine writes nothing from there on, and its logs are NaN)."""
    unwritten = np.flatnonzero(np.isnan(runs.x_log[0, :, 0]))
    return int(unwritten[0]) if runs.status[0] != 0 and unwritten.size else runs.x_log.shape[1]


def open_loop_chunks(engine, config: GeneratorConfig, scenario: Scenario, estimator: str,
                     chunk: int | None = CHUNK_SAMPLES):
    """The records of an estimation-only run: the arm under the feed-forward torque of the
    scenario's reference with the true noise drawn from its seed, and the filter on what its
    sensors deliver, ``chunk`` samples at a time (None: all at once), the same numbers: the
    batch engine runs a block a chunk, each carrying on from the state the last one left; any
    other engine, call by call. Ends with a :class:`Stop` at a sample the C refuses."""
    arm = config.plant()
    step = filter_step(arm, estimator, config.filter)
    batch, backend = _engines(engine)
    nx, outputs_of = step.nx, filter_outputs(step.nj)
    parts = np.cumsum([step.n, step.n ** 2, step.n ** 2, nx ** 2, step.n_stats])
    start_state, start_outputs = _filter_start(step, scenario)
    state, x = start_state[0], np.array(scenario.x0, dtype=float)
    y = np.full(nx, np.nan)  # what the filter was delivered last (nothing yet)
    before = None  # τ, ρ, w of the sample before a chunk: what moves the arm to its first
    for first, t, rho, q, r, w, v in signal_chunks(scenario, config.discretisation.Te, chunk):
        tau = feedforward_torque(arm, scenario.reference, t)
        theta_d = scenario.reference.evaluate(t)[0]
        # Sample k's step takes the arm from x(k−1) under τ(k−1), ρ(k−1), w(k−1); the run's
        # sample 0 is its start (no step), recorded from the scenario.
        drive = [a[:len(t) - 1] for a in (tau, rho, w)]
        if before is not None:
            drive = [np.vstack([b, d]) for b, d in zip(before, drive)]
        before = (tau[-1:], rho[-1:], w[-1:])
        v_steps = v[1:] if first == 0 else v
        stepped_from = first + (first == 0)  # the chunk's first sample a step gives
        stop = None
        if batch is not None and _block_may_start(first, v[0]):
            runs = batch.run(step.name, state, x, drive[0], drive[1][None], drive[2][None],
                             v_steps[None])
            done = _logged(runs)
            state, x = runs.state[0], runs.x[0]
            xs, ys, states = runs.x_log[0, :done], runs.y_log[0, :done], runs.state_log[0, :done]
            outputs = {name: value[:done] for name, value
                       in batch.loops[step.name].split_outputs(runs.out_log[0]).items()}
            if done:
                y = ys[-1]
            if runs.status[0] != 0:
                stop = Stop(stepped_from + done, int(runs.status[0]), x.copy())
        else:
            xs, ys, states, rows = [], [], [], {name: [] for name in outputs_of}
            for i, v_i in enumerate(v_steps):
                arm_state = x  # what a refused call was given
                try:
                    arm_state, reading = _arm_sample(backend, x, drive[0][i], drive[1][i],
                                                     drive[2][i], y, v_i)
                    out = backend.evaluate(step.name, *np.split(state, parts), drive[0][i],
                                           reading)
                except EvaluationError as error:
                    stop = _refusal(error, stepped_from + i, arm_state)
                    break
                x, y, state = arm_state, reading, np.concatenate(out[:6])
                xs.append(x)
                ys.append(y)
                states.append(state)
                for name, value in zip(outputs_of, out[6:]):
                    rows[name].append(value)
            outputs = {name: np.reshape(rows[name], (len(xs), size))
                       for name, size in outputs_of.items()}
            xs, ys = np.reshape(xs, (-1, nx)), np.reshape(ys, (-1, nx))
            states = np.reshape(states, (len(xs), state.size))
        if first == 0:
            xs, ys = np.vstack([scenario.x0, xs]), np.vstack([np.add(scenario.x0, v[0]), ys])
            states = np.vstack([start_state, states])
            outputs = {name: np.vstack([start_outputs[name], outputs[name]])
                       for name in outputs_of}
        kept = len(xs)
        truth = Truth(t[:kept], xs, ys, tau[:kept], rho[:kept], theta_d[:kept], q[:kept],
                      r[:kept], 0 if stop is None else stop.status)
        yield Chunk(first, truth, _filter_estimates(step, states, outputs), stop=stop)
        if stop is not None:
            return


def closed_loop_chunks(engine, config: GeneratorConfig, scenario: Scenario, law: str,
                       estimator: str, threshold: float, chunk: int | None = CHUNK_SAMPLES,
                       keep_states: bool = True):
    """The records of :func:`simulate_closed_loop`, ``chunk`` samples at a time (None: all at
    once), the same numbers: the batch engine runs a block a chunk, each carrying on from the
    arm, the controller's state and the last reading the one before left (the
    :class:`ClosedLoop` that runs the chunks it cannot). Without ``keep_states`` the estimates
    hold x̂ alone (P, Q̂, R̂ None). Ends with a :class:`Stop` at a sample the C refuses."""
    step = controller_step(config, estimator)
    batch, backend = _engines(engine)
    loop = ClosedLoop(backend, step, scenario, law, threshold)
    steps = _steps(scenario, config.discretisation.Te)
    for first, t, rho, q, r, w, v in signal_chunks(scenario, config.discretisation.Te, chunk):
        references = scenario.reference.evaluate(t)
        if len(w) < len(t):  # the run's last sample: the arm is not moved on
            w = np.vstack([w, np.zeros((1, step.filter.nx))])
        stop = None
        if batch is not None and _block_may_start(first, v[0]):
            runs = batch.run(step.name, loop.state, loop.x, np.hstack(references), rho[None],
                             w[None], v[None], state_log=keep_states)
            done = _logged(runs)
            loop.state, loop.x = runs.state[0], runs.x[0]
            outputs = {name: value[:done] for name, value
                       in batch.loops[step.name].split_outputs(runs.out_log[0]).items()}
            x, y, tau = runs.x_log[0, :done], runs.y_log[0, :done], outputs["tau"]
            states = runs.state_log[0, :done] if keep_states else None
            logs = {name: outputs[name] for name, _ in step.log_outputs}
            if done:
                loop.y = y[-1]
            if runs.status[0] != 0:
                stop = Stop(first + done, int(runs.status[0]), loop.x.copy())
        else:
            x, y, tau, states, logs = [], [], [], [], {name: [] for name, _ in step.log_outputs}
            for i in range(len(t)):
                arm_state = loop.x  # what a refused call was given
                try:
                    arm_state, reading, out = loop.sample(
                        tuple(part[i] for part in references), rho[i],
                        w[i] if first + i < steps else None, v[i])
                except EvaluationError as error:
                    stop = _refusal(error, first + i, arm_state)
                    break
                x.append(arm_state)
                y.append(reading)
                tau.append(out[1])
                if keep_states:
                    states.append(out[0])
                for (name, _), value in zip(step.log_outputs, out[2:]):
                    logs[name].append(value)
            x, y = np.reshape(x, (-1, step.filter.nx)), np.reshape(y, (-1, step.filter.nx))
            tau = np.reshape(tau, (-1, step.nj))
            states = np.reshape(states, (len(x), step.size)) if keep_states else None
            logs = {name: np.reshape(logs[name], (len(x), size))
                    for name, size in step.log_outputs}
        kept = len(x)
        truth = Truth(t[:kept], x, y, tau, rho[:kept], references[0][:kept], q[:kept], r[:kept],
                      0 if stop is None else stop.status)
        yield Chunk(first, *_closed_loop_records(step, truth, states, logs), stop=stop)
        if stop is not None:
            return


# -- detection and the summary --------------------------------------------------------------


def alarms(estimates: Estimates, t: np.ndarray, threshold: float, warmup: float) -> np.ndarray:
    """Per-actuator alarm at every sample: the residual above ``threshold`` after ``warmup``.

    The residual of actuator j is the filter's lower confidence bound of its loss (the
    filter's ``residual`` output); a loss is positive, so only the upper side alarms. (N+1, 3)
    booleans; all False for filters without ρ̂.
    """
    joints = estimates.residual.shape[1]
    if estimates.x_hat.shape[1] <= 2 * joints:
        return np.zeros((len(t), joints), dtype=bool)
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


def actuator_outcomes(scenario: Scenario, t: np.ndarray, alarm: np.ndarray,
                      x_hat: np.ndarray) -> list[tuple]:
    """Per actuator: (its first fault or None, the time of the first alarm at or after it or
    None, the mean of ρ̂j over the last second or None without ρ̂, false alarm: an alarm
    before the fault, or on a healthy actuator) — summary.json's fields, unrounded."""
    joints = alarm.shape[1]
    joint = x_hat.shape[1] > 2 * joints
    last_second = t >= t[-1] - 1.0 + 1e-12
    outcomes = []
    for j in range(joints):
        fault = scenario.fault_of(j + 1)
        onset = fault.time if fault else np.inf
        after = np.flatnonzero(alarm[:, j] & (t >= onset - 1e-12))
        before = alarm[:, j] & (t < onset - 1e-12)
        outcomes.append((fault, float(t[after[0]]) if fault and after.size else None,
                         float(np.mean(x_hat[last_second, 2 * joints + j])) if joint else None,
                         bool(before.any() or (not fault and alarm[:, j].any()))))
    return outcomes


RECOVERY_BOUND = 0.01  # rad: the issue's |e| bound
RECOVERY_WINDOW = 0.1  # s: trailing RMS window of the error
RECOVERY_HOLD = 0.2    # s: the error must stay recovered this long
SMOOTHNESS_WINDOW = 21  # samples: the torque's sample-to-sample part is τ less this centred mean


class _TorqueSmoothness:
    """Per actuator, the torque's sample-to-sample part (τ less its centred mean over
    :data:`SMOOTHNESS_WINDOW` samples) as a share of the torque's RMS, over two periods after
    the warm-up: before and from the first sample marked ``later`` on (the summary: φ1 < 1,
    the switch has left the H∞ law; a campaign row: the fault). Left out: the samples within
    half a window of the mark, whose means mix the two periods (a switch steps the torque),
    and the first and last half-windows of a run, whose means are not centred. Streamed: each
    sum is the whole run's."""

    def __init__(self, joints: int):
        self.mean = _MovingMean(SMOOTHNESS_WINDOW)
        self.rows = np.empty((0, joints))  # τ of the samples whose mean is not given yet
        self.since = 0  # sample index of rows[0]
        # sample indices of the first sample after the warm-up and of the first marked one
        # (the masks are monotone: t ≥ a time)
        self.warm, self.mark = None, None
        self.sums = {period: (np.zeros(joints), np.zeros(joints)) for period in (0, 1)}

    def add(self, tau: np.ndarray, later: np.ndarray, after_warmup: np.ndarray) -> None:
        start = self.since + len(self.rows)  # sample index of tau[0]
        if self.warm is None and after_warmup.any():
            self.warm = start + int(np.argmax(after_warmup))
        if self.mark is None and (after_warmup & later).any():
            self.mark = start + int(np.argmax(after_warmup & later))
        self.rows = np.vstack([self.rows, tau])
        self._take(*self.mean.add(tau))

    def _periods(self, k: np.ndarray) -> np.ndarray:
        """The period of samples ``k``: 0 before the mark, 1 from it on, −1 left out. A mean is
        given out only once the samples half a window after it have come, so the warm-up's end
        and the mark are known for every sample given out."""
        half = SMOOTHNESS_WINDOW // 2
        mark = np.inf if self.mark is None else self.mark
        out = (k < half) | (k < (np.inf if self.warm is None else self.warm)) | (
            np.abs(k - mark) <= half)
        return np.where(out, -1, np.where(k >= mark, 1, 0))

    def _take(self, first: int, means: np.ndarray) -> None:
        if not len(means):
            return
        at = slice(first - self.since, first - self.since + len(means))
        tau, period = self.rows[at], self._periods(np.arange(first, first + len(means)))
        for p, (wiggle, power) in self.sums.items():
            mine = period == p
            self.sums[p] = (_add_rows(wiggle, (tau[mine] - means[mine]) ** 2),
                            _add_rows(power, tau[mine] ** 2))
        self.rows = self.rows[at.stop:]  # given out: no later mean needs these samples' own values
        self.since = first + len(means)

    def result(self) -> tuple[list[float] | None, list[float] | None]:
        """The shares per actuator before and from the mark (None: an empty period)."""
        first, means = self.mean.finish()
        keep = max(0, len(means) - SMOOTHNESS_WINDOW // 2)  # the last half-window: not centred
        self._take(first, means[:keep])
        out = []
        for p in (0, 1):
            wiggle, power = self.sums[p]
            out.append([float(v) for v in np.sqrt(wiggle / power)] if np.all(power > 0)
                       else None)
        return tuple(out)


def torque_sample_to_sample(tau: np.ndarray, later: np.ndarray, after_warmup: np.ndarray
                            ) -> tuple[list[float] | None, list[float] | None]:
    """:class:`_TorqueSmoothness` of a whole run: per actuator, before and from the first
    sample after the warm-up marked ``later``."""
    smoothness = _TorqueSmoothness(tau.shape[1])
    smoothness.add(tau, later, after_warmup)
    return smoothness.result()


def chunk_alarms(chunk: Chunk, threshold: float, warmup: float) -> np.ndarray:
    """The alarms at a chunk's samples: the controller's own in closed loop, else the
    detector's on the filter's residual (:func:`alarms`)."""
    if chunk.log is not None:
        return chunk.log.alarm
    return alarms(chunk.estimates, chunk.truth.t, threshold, warmup)


def _settled_on(settled: float | None, t: np.ndarray, ok: np.ndarray) -> float | None:
    """:func:`settled_from` of a run continued by samples ``t`` (``ok`` at each of them), from
    its value for the samples before them (None: there were none, or the last was not ok)."""
    since = settled_from(t, ok)
    return settled if settled is not None and since == t[0] else since


def _add_rows(sums: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """``sums`` plus the column sums of ``rows``. np.sum(axis=0) of a C-ordered array adds its
    rows one after the other, which ``sums`` carried on as a first row continues: chunk after
    chunk, the whole array's column sums, bit for bit."""
    return np.add.reduce(np.vstack([sums, rows]), axis=0)


class _PlannedSum:
    """np.sum of a 1-D float64 array of ``size`` values, taken as the values come in order.

    NumPy sums pairwise: blocks of at most 128 values, each summed as ``np.add.reduce`` sums
    it, combined in the order of its halving of the array, which depends on the size only; so
    does this, and a streamed run's means are the whole array's bit for bit. Values that never
    come (a run that stopped) count as 0."""

    BLOCK = 128  # NumPy's PW_BLOCKSIZE

    def __init__(self, size: int):
        self.count = 0  # values added
        self._pending = np.empty(0)  # values of the block not yet complete
        self._total = None
        self._tree = self._halves(size)
        self._wanted = next(self._tree)

    @classmethod
    def _halves(cls, size: int):
        """Asks for each block's sum in turn (yields its size); returns the array's sum."""
        if size <= cls.BLOCK:
            return (yield size)
        half = size // 2 - (size // 2) % 8
        return (yield from cls._halves(half)) + (yield from cls._halves(size - half))

    def _sum_block(self) -> None:
        block, self._pending = self._pending[:self._wanted], self._pending[self._wanted:]
        try:
            self._wanted = self._tree.send(np.add.reduce(block))
        except StopIteration as done:
            self._total = done.value

    def add(self, values: np.ndarray) -> None:
        values = np.ravel(values)  # row after row, as np.sum reads a C-ordered array
        self.count += values.size
        self._pending = np.concatenate([self._pending, values])
        while self._total is None and self._pending.size >= self._wanted:
            self._sum_block()

    def total(self) -> float:
        while self._total is None:
            self._sum_block()
        return self._total


class _TrailingRms:
    """:func:`trailing_rms` of a stream, part by part: the running sum of squares is carried
    on (np.cumsum adds in order), so each value is the whole array's bit for bit."""

    def __init__(self, window: int):
        self.window = window
        self.count = 0              # values seen
        self._sums = np.zeros(1)    # Σ of the squares of the first m values, m = _since..count
        self._since = 0

    def add(self, values: np.ndarray) -> np.ndarray:
        carried = np.cumsum(np.concatenate([self._sums[-1:], values ** 2]))[1:]
        sums = np.concatenate([self._sums, carried])
        k = np.arange(self.count + 1, self.count + len(values) + 1)
        lo = np.maximum(0, k - self.window)
        levels = np.sqrt((sums[k - self._since] - sums[lo - self._since]) / (k - lo))
        self.count += len(values)
        needed = max(0, self.count + 1 - self.window)  # the oldest sum a later window starts at
        self._sums, self._since = sums[needed - self._since:], needed
        return levels


def trailing_rms(values: np.ndarray, window: int) -> np.ndarray:
    """RMS of the last ``window`` samples at every sample (fewer at the start)."""
    return _TrailingRms(window).add(values)


class _MovingMean:
    """np.convolve(column, np.ones(window) / window, "same") of each column of a stream of
    rows, given out as each value's window is complete (the rest by :meth:`finish`): each value
    is the same dot product of the same samples as the whole column's, bit for bit."""

    def __init__(self, window: int):
        self.window = window
        self._before = window // 2  # samples of a value's window before it ("same" centres it)
        self.given = 0              # values given out
        self._rows = None           # the samples the windows of later values need
        self._since = 0             # index of _rows[0]

    def add(self, rows: np.ndarray) -> tuple[int, np.ndarray]:
        """Take ``rows``; returns the index of the first value given out and the values."""
        self._rows = rows if self._rows is None else np.vstack([self._rows, rows])
        if len(self._rows) < self.window:
            return self.given, self._rows[:0]
        return self._give(self._since + len(self._rows) - (self.window - 1 - self._before))

    def finish(self) -> tuple[int, np.ndarray]:
        """The values left, up to the last sample (a run shorter than the window is averaged
        over its length, as the whole run's window is)."""
        if self._rows is None:
            return 0, np.empty((0, 0))
        self.window = min(self.window, self._since + len(self._rows))
        return self._give(self._since + len(self._rows))

    def _give(self, until: int) -> tuple[int, np.ndarray]:
        kernel = np.ones(self.window) / self.window
        same = np.stack([np.convolve(column, kernel, "same") for column in self._rows.T], axis=1)
        first, values = self.given, same[self.given - self._since:until - self._since]
        self.given = until
        # what later values' windows need, and a whole window more: np.convolve swaps its
        # arguments, and sums in another order, for data shorter than the kernel
        needed = min(until - self._before, self._since + len(self._rows) - self.window)
        if needed > self._since:
            self._rows, self._since = self._rows[needed - self._since:], needed
        return first, values


class _SpilledValues:
    """A stream of non-negative float64 values, one a sample of a run, kept in a scratch file
    (in ``scratch``; None: the system's temporary folder) instead of memory."""

    READ = 1 << 16  # values read back at a time

    def __init__(self, scratch: Path | None):
        self._file = tempfile.TemporaryFile(dir=scratch)
        self.count = 0

    def close(self) -> None:
        self._file.close()

    def append(self, values: np.ndarray) -> None:
        self._file.seek(0, os.SEEK_END)
        self._file.write(np.ascontiguousarray(values, dtype=np.float64).tobytes())
        self.count += len(values)

    def blocks(self, start: int):
        """The values from the ``start``-th on, block by block: (index of the first, values)."""
        self._file.seek(8 * start)
        for first in range(start, self.count, self.READ):
            size = min(self.READ, self.count - first)
            yield first, np.frombuffer(self._file.read(8 * size), dtype=np.float64)

    def median(self, start: int) -> float:
        """np.median of the values from the ``start``-th on, in bounded memory: the middle
        order statistics found by bisection on the values' bits (non-negative floats order as
        their bits do), their mean; NaN when there are none or one is NaN, as np.median."""
        size = self.count - start
        if size == 0 or any(np.isnan(values).any() for _, values in self.blocks(start)):
            return np.nan
        return float(np.mean([self._order_statistic(start, rank)
                              for rank in sorted({(size - 1) // 2, size // 2})]))

    def _order_statistic(self, start: int, rank: int) -> np.float64:
        low, high = 0, int(np.float64(np.inf).view(np.int64))
        while low < high:
            middle = (low + high) // 2
            at_most = sum(int(np.count_nonzero(values.view(np.int64) <= middle))
                          for _, values in self.blocks(start))
            low, high = (low, middle) if at_most > rank else (middle + 1, high)
        return np.int64(low).view(np.float64)

    def first_run(self, start: int, bound: float, length: int) -> int | None:
        """The first index k ≥ ``start`` from which ``length`` values in a row are ≤ ``bound``
        (None: nowhere in the stream)."""
        in_a_row = 0  # values ≤ bound in a row up to the last block's end
        for first, values in self.blocks(start):
            ok = values <= bound
            at = np.arange(len(ok))
            last_bad = np.maximum.accumulate(np.where(ok, -1 - in_a_row, at))
            counts = at - last_bad
            reached = np.flatnonzero(counts >= length)
            if reached.size:
                return first + int(reached[0]) - length + 1
            in_a_row = int(counts[-1])
        return None


class _Last:
    """The last ``size`` rows of a stream of row-aligned arrays (copies: a chunk's arrays are
    often views of its whole logs)."""

    def __init__(self, size: int):
        self.size, self.rows = size, None

    def add(self, *arrays: np.ndarray) -> None:
        if self.rows is not None:
            arrays = [np.concatenate([kept, new]) for kept, new in zip(self.rows, arrays)]
        self.rows = [a[-self.size:].copy() for a in arrays]


class _NoisePhase:
    """One phase of the true noise in the summary: the position error's RMS and the share of
    samples within 3σ of the measurement noise, from 0.2 s after the phase began (the first
    phase: from 2 s) to the next phase."""

    def __init__(self, start: float, end: float, since: float, joints: int):
        self.start, self.end, self.since = start, end, since
        self.count, self.inside, self.squares = 0, 0, np.zeros(joints)

    def add(self, t: np.ndarray, position_error: np.ndarray, inside: np.ndarray) -> None:
        window = (t >= self.since) & (t < self.end)
        self.count += int(np.count_nonzero(window))
        self.inside += int(np.count_nonzero(inside[window]))
        self.squares = _add_rows(self.squares, position_error[window] ** 2)

    def row(self) -> dict:
        return {"start": self.start, "end": None if np.isinf(self.end) else self.end,
                "position_rms": [float(v) for v in np.sqrt(self.squares / self.count)],
                "fraction_within_3sigma": float(self.inside / self.count)}


class RunSummary:
    """A run's summary.json, accumulated chunk by chunk (:meth:`add`) in memory that does not
    grow with the run, with the numbers of the whole run's arrays bit for bit: each sum or mean
    is taken in NumPy's order (:class:`_PlannedSum`, :func:`_add_rows`, ...), each window of a
    fixed length is kept whole. The one figure that needs every sample, the median of a faulted
    joint's trailing error (its recovery bound), is read back from a scratch file in
    ``scratch`` (None: the system's temporary folder)."""

    def __init__(self, scenario: Scenario, Te: float, *, backend: str, controller: str,
                 estimator: str, threshold: float, closed_loop: bool,
                 scratch: Path | None = None):
        self.scenario, self.Te = scenario, Te
        self.head = {"scenario": scenario.name, "backend": backend, "controller": controller,
                     "estimator": estimator, "seed": scenario.seed, "threshold": threshold,
                     "warmup": scenario.detector.warmup}
        steps = _steps(scenario, Te)
        self.first_fault = min((f.time for f in scenario.faults), default=steps * Te + 1.0)
        planned = dict.fromkeys(("pre", "post", "settled", "after_warmup"), 0)
        for first in range(0, steps + 1, CHUNK_SAMPLES):
            t = np.arange(first, min(first + CHUNK_SAMPLES, steps + 1)) * Te
            for name, mask in self._masks(t).items():
                planned[name] += int(np.count_nonzero(mask))
        self.samples, nj = 0, scenario.joints
        self.detected, self.false_alarm = [None] * nj, [False] * nj
        self.last_second = _Last(int(np.ceil(1.0 / Te)) + 2)  # t, alarm, x̂ of the last second
        self.tracking = {name: _PlannedSum(nj * planned[name]) for name in ("pre", "post")}
        self.max_abs_tau, self.held_tau = None, None  # the latest τ waits: τ(N) is never applied
        self.settled = 0
        self.position_squares, self.velocity_squares = np.zeros(nj), np.zeros(nj)
        self.inside_settled, self.within_from, self.moving_within_from = 0, None, None
        self.moving = _MovingMean(min(steps + 1, max(1, int(round(0.1 / Te)))))
        self.nis, self.nis_count, self.nis_finite = _PlannedSum(planned["settled"]), 0, False
        starts = sorted(p.start for p in scenario.noise)
        self.phases = [_NoisePhase(start, starts[i + 1] if i + 1 < len(starts) else np.inf,
                                   max(start + 0.2, 2.0 if i == 0 else 0.0), nj)
                       for i, start in enumerate(starts)]
        self.finite = True
        self.positive_definite = dict.fromkeys(("P", "Q_hat", "R_hat"), True)
        self.guards = np.zeros(2)
        self.gated, self.not_delivered = np.zeros(2 * nj, dtype=int), np.zeros(2 * nj, dtype=int)
        self.loss_jumps = [[] for _ in range(nj)]
        self.control = (_ControlSummary(scenario, Te, planned["after_warmup"], scratch)
                        if closed_loop else None)

    def _masks(self, t: np.ndarray) -> dict[str, np.ndarray]:
        warmup = self.scenario.detector.warmup
        return {"pre": (t >= warmup) & (t < self.first_fault), "post": t >= self.first_fault,
                "settled": t >= 2.0, "after_warmup": t >= warmup - 1e-12}

    def add(self, chunk: Chunk, alarm: np.ndarray) -> None:
        """Take the chunk's samples, with its alarms (:func:`chunk_alarms`)."""
        truth, estimates = chunk.truth, chunk.estimates
        t = truth.t
        if not len(t):
            return
        masks, nj = self._masks(t), self.scenario.joints
        for j, (_, detected, _, false_alarm) in enumerate(
                actuator_outcomes(self.scenario, t, alarm, estimates.x_hat)):
            self.detected[j] = detected if self.detected[j] is None else self.detected[j]
            self.false_alarm[j] = self.false_alarm[j] or false_alarm
        self.last_second.add(t, alarm, estimates.x_hat)
        error = truth.x[:, :nj] - truth.theta_ref
        for name, total in self.tracking.items():
            total.add(error[masks[name]] ** 2)
        taus = truth.tau if self.held_tau is None else np.vstack([self.held_tau, truth.tau])
        if len(taus) > 1:
            peak = np.abs(taus[:-1]).max(axis=0)
            self.max_abs_tau = peak if self.max_abs_tau is None else np.maximum(self.max_abs_tau,
                                                                                 peak)
        self.held_tau = taus[-1:]

        position_error = estimates.x_hat[:, :nj] - truth.x[:, :nj]
        inside = np.all(np.abs(position_error) <= 3 * np.sqrt(truth.measurement)[:, None], axis=1)
        settled = masks["settled"]
        self.settled += int(np.count_nonzero(settled))
        self.position_squares = _add_rows(self.position_squares, position_error[settled] ** 2)
        self.velocity_squares = _add_rows(
            self.velocity_squares,
            (estimates.x_hat[settled, nj:2 * nj] - truth.x[settled, nj:]) ** 2)
        self.inside_settled += int(np.count_nonzero(inside[settled]))
        self.within_from = _settled_on(self.within_from, t, inside)
        self._moving_rms(*self.moving.add(position_error ** 2))
        nis = estimates.nis[settled]
        self.nis.add(np.where(np.isnan(nis), 0.0, nis))  # np.nanmean: NaN counts 0, not counted
        self.nis_count += int(np.count_nonzero(~np.isnan(nis)))
        self.nis_finite = self.nis_finite or bool(np.isfinite(nis).any())
        for phase in self.phases:
            phase.add(t, position_error, inside)

        finite = bool(np.all(np.isfinite(estimates.x_hat)) and np.all(np.isfinite(estimates.P)))
        if self.finite and finite:  # else not positive definite whatever the matrices
            for name in self.positive_definite:
                self.positive_definite[name] = (self.positive_definite[name]
                                                and bool(positive_definite(getattr(estimates, name)).all()))
        self.finite = self.finite and finite
        self.guards += estimates.guards.sum(axis=0)
        self.gated = self.gated + np.sum(estimates.gated == 1, axis=0)
        self.not_delivered = self.not_delivered + np.sum(estimates.gated == 2, axis=0)
        for j in range(nj):
            self.loss_jumps[j] += [round(float(v), 9) for v in t[np.flatnonzero(estimates.jumps[:, j])]]
        if self.control is not None:
            self.control.add(truth, chunk.log, error, masks["after_warmup"])
        self.samples += len(t)

    def _moving_rms(self, first: int, mean_squares: np.ndarray) -> None:
        """Take the position error's 0.1 s moving mean square from sample ``first`` on."""
        if len(mean_squares):
            t = np.arange(first, first + len(mean_squares)) * self.Te
            sigma = np.sqrt(self.scenario.noise_levels(t)[1])
            self.moving_within_from = _settled_on(
                self.moving_within_from, t,
                np.all(np.sqrt(mean_squares) <= 3 * sigma[:, None], axis=1))

    def result(self, stop: Stop | None = None) -> dict:
        """summary.json of the samples taken, the run's ``stop`` added when it ended early."""
        self._moving_rms(*self.moving.finish())
        actuators = []
        for j, ((fault, _, estimate, _), detected) in enumerate(
                zip(actuator_outcomes(self.scenario, *self.last_second.rows), self.detected)):
            actuators.append({
                "index": j + 1,
                "fault_time": fault.time if fault else None,
                "fault_loss": fault.loss if fault else None,
                "detected_time": round(detected, 9) if detected is not None else None,
                "detection_delay": (round(detected - fault.time, 9) if detected is not None
                                    else None),
                "estimated_loss": estimate,
                "false_alarm": self.false_alarm[j],
            })

        def rms(total):
            return float(np.sqrt(total.total() / total.count)) if total.count else None

        settled = self.settled > 0  # null, not NaN (which is not JSON), for a run ending before 2 s
        summary = {
            **self.head,
            "actuators": actuators,
            "tracking_rms": {"pre_fault": rms(self.tracking["pre"]),
                             "post_fault": rms(self.tracking["post"])},
            "max_abs_tau": (None if self.max_abs_tau is None
                            else [float(v) for v in self.max_abs_tau]),
            "estimation": {
                "position_rms_after_2s": [float(v) for v in
                                          np.sqrt(self.position_squares / self.settled)]
                if settled else None,
                "velocity_rms_after_2s": [float(v) for v in
                                          np.sqrt(self.velocity_squares / self.settled)]
                if settled else None,
                "fraction_within_3sigma_after_2s": float(self.inside_settled / self.settled)
                if settled else None,
                "within_3sigma_from": self.within_from,
                "moving_rms_within_3sigma_from": self.moving_within_from,
                "nis_mean_after_2s": float(self.nis.total() / self.nis_count)
                if self.nis_finite else None,
                "noise_phases": [phase.row() for phase in self.phases if phase.count],
            },
            "health": {
                "finite": self.finite,
                "P_positive_definite": self.finite and self.positive_definite["P"],
                "Q_hat_positive_definite": self.finite and self.positive_definite["Q_hat"],
                "R_hat_positive_definite": self.finite and self.positive_definite["R_hat"],
                "guards": {"cholesky_P": int(self.guards[0]), "cholesky_Pyy": int(self.guards[1])},
                # Per measurement channel θ1..θ3, ω1..ω3: samples the innovation gate left out,
                # samples the sensor delivered nothing.
                "gated": [int(v) for v in self.gated],
                "not_delivered": [int(v) for v in self.not_delivered],
                "loss_jumps": self.loss_jumps,
            },
        }
        if self.control is not None:
            summary["control"] = self.control.result()
        if stop is not None:
            summary["stopped"] = {"time": round(stop.sample * self.Te, 9), "sample": stop.sample,
                                  "duration": self.scenario.duration, "status": stop.status,
                                  "reason": stop.reason()}
        return summary


class _ControlSummary:
    """The closed-loop part of :class:`RunSummary`.

    Per fault: the RMS of the tracking error e = θ − θd over all joints in the second after it;
    the recovery time, from the fault until the faulted joint's 100 ms trailing RMS error is
    back below max(0.01 rad, 1.5 × the median of that trailing RMS over the run after the
    warm-up) and stays there for 0.2 s (the process noise of the paper's scenarios alone keeps
    |e| above 0.01 rad most of the time, so the bound is the larger of the two: the fault's
    transient is over when the error is back to the joint's usual level); the effort ∫‖τ‖² dt
    in that second. Over the run after the warm-up: RMS error, effort, the least φ1, and the instants
    the switch left or regained the H∞ law.
    """

    def __init__(self, scenario: Scenario, Te: float, planned_after_warmup: int,
                 scratch: Path | None):
        self.Te = Te
        self.hold = int(round(RECOVERY_HOLD / Te))
        self.faults = sorted(scenario.faults, key=lambda f: f.time)
        self.next_second = [([], []) for _ in self.faults]  # errors, efforts in the second after
        self.fault_sample = [None] * len(self.faults)
        # per faulted joint: its trailing RMS error, and every sample's of it (for the median)
        self.levels = {f.actuator - 1: (_TrailingRms(int(round(RECOVERY_WINDOW / Te))),
                                        _SpilledValues(scratch)) for f in self.faults}
        self.warm_sample = None  # the first sample after the warm-up
        self.tracking = _PlannedSum(scenario.joints * planned_after_warmup)
        self.effort = _PlannedSum(planned_after_warmup)
        self.phi1_min, self.phi1_before = None, np.empty(0)
        self.switch_to_ftc, self.switch_to_hinf = [], []
        self.smoothness = _TorqueSmoothness(scenario.joints)
        self.samples = 0

    def add(self, truth: Truth, log: ControllerLog, error: np.ndarray,
            after_warmup: np.ndarray) -> None:
        t = truth.t
        effort = np.sum(truth.tau ** 2, axis=1)
        for i, fault in enumerate(self.faults):
            second = (t >= fault.time - 1e-12) & (t < fault.time + 1.0 - 1e-12)
            if second.any():
                self.next_second[i][0].append(error[second])
                self.next_second[i][1].append(effort[second])
            onset = np.flatnonzero(t >= fault.time - 1e-12)
            if self.fault_sample[i] is None and onset.size:
                self.fault_sample[i] = self.samples + int(onset[0])
        for j, (trailing, levels) in self.levels.items():
            levels.append(trailing.add(error[:, j]))
        if after_warmup.any():
            if self.warm_sample is None:
                self.warm_sample = self.samples + int(np.argmax(after_warmup))
            least = float(log.phi1[after_warmup].min())
            self.phi1_min = least if self.phi1_min is None else min(self.phi1_min, least)
        self.tracking.add(error[after_warmup] ** 2)
        self.effort.add(effort[after_warmup])
        self.smoothness.add(truth.tau, log.phi1 < 1.0, after_warmup)
        phi1 = np.concatenate([self.phi1_before, log.phi1])
        shift = 1 - len(self.phi1_before)  # from a transition's index in phi1 to its sample in t
        self.switch_to_ftc += [round(float(v), 9) for v in
                               t[np.flatnonzero((phi1[1:] < 1.0) & (phi1[:-1] >= 1.0)) + shift]]
        self.switch_to_hinf += [round(float(v), 9) for v in
                                t[np.flatnonzero((phi1[1:] >= 1.0) & (phi1[:-1] < 1.0)) + shift]]
        self.phi1_before = log.phi1[-1:]
        self.samples += len(t)

    def result(self) -> dict:
        faults = []
        for fault, (errors, efforts), onset in zip(self.faults, self.next_second,
                                                   self.fault_sample):
            levels = self.levels[fault.actuator - 1][1]
            median = levels.median(levels.count if self.warm_sample is None else self.warm_sample)
            bound = max(RECOVERY_BOUND, 1.5 * median)
            recovered = None if onset is None else levels.first_run(onset, bound, self.hold)
            faults.append({
                "actuator": fault.actuator, "time": fault.time, "loss": fault.loss,
                "tracking_rms_next_second": float(np.sqrt(np.mean(np.concatenate(errors) ** 2)))
                if errors else None,
                "recovery_bound": bound,
                "recovery_time": (None if recovered is None
                                  else round(float(recovered * self.Te - fault.time), 9)),
                "effort_next_second": float(np.sum(np.concatenate(efforts)) * self.Te)
                if efforts else None,
            })
        for _, levels in self.levels.values():
            levels.close()  # its folder may be renamed next (where the file has a name)
        warm = self.warm_sample is not None  # else null, not NaN: a run that ends in its warm-up
        return {
            "faults": faults,
            "tracking_rms_after_warmup": float(np.sqrt(self.tracking.total() / self.tracking.count))
            if warm else None,
            "effort_after_warmup": float(self.effort.total() * self.Te),
            "phi1_min_after_warmup": self.phi1_min if warm else None,
            "switch_to_ftc": self.switch_to_ftc,
            "switch_to_hinf": self.switch_to_hinf,
            "torque_sample_to_sample": dict(zip(("before_switch", "after_switch"),
                                                self.smoothness.result())),
        }


def control_summary(scenario: Scenario, truth: Truth, log: ControllerLog) -> dict:
    """The ``control`` section of a closed-loop run's summary (recovery, effort, tracking,
    switching, smoothness: :class:`_ControlSummary`) from the run held whole."""
    after_warmup = truth.t >= scenario.detector.warmup - 1e-12
    control = _ControlSummary(scenario, float(truth.t[1] - truth.t[0]),
                              int(np.count_nonzero(after_warmup)), None)
    control.add(truth, log, truth.x[:, :scenario.joints] - truth.theta_ref, after_warmup)
    return control.result()


def summarize(scenario: Scenario, truth: Truth, estimates: Estimates,
              log: ControllerLog | None = None, *, backend: str, controller: str,
              estimator: str, threshold: float) -> dict:
    """The summary.json of a run held whole (``log``: a closed loop's, which adds its control
    figures): :class:`RunSummary` given the run as one chunk."""
    summary = RunSummary(scenario, float(truth.t[1] - truth.t[0]), backend=backend,
                         controller=controller, estimator=estimator, threshold=threshold,
                         closed_loop=log is not None)
    whole = Chunk(0, truth, estimates, log)
    summary.add(whole, chunk_alarms(whole, threshold, scenario.detector.warmup))
    return summary.result()


# -- output ---------------------------------------------------------------------------------


def trajectory_columns(joints: int) -> list[str]:
    """trajectory.csv's columns on an arm of ``joints``."""
    states = range(2 * joints)
    return (["time"] + [f"x{i + 1}" for i in states] + [f"x{i + 1}_hat" for i in states]
            + [f"rho{j + 1}" for j in range(joints)] + [f"rho{j + 1}_hat" for j in range(joints)]
            + [f"theta{j + 1}_ref" for j in range(joints)] + [f"tau{j + 1}" for j in range(joints)]
            + ["phi1"] + [f"alarm{j + 1}" for j in range(joints)])



def trajectory_csv(truth: Truth, estimates: Estimates, alarm: np.ndarray,
                   phi1: np.ndarray | None = None, header: bool = True) -> bytes:
    """trajectory.csv's rows of the samples of ``truth`` (a whole run, or a chunk of one:
    ``header`` only on the first)."""
    n, joints = estimates.x_hat.shape[1], truth.rho.shape[1]
    rho_hat = (estimates.x_hat[:, 2 * joints:] if n > 2 * joints
               else np.full((len(truth.t), joints), np.nan))
    if phi1 is None:  # no switch in open loop: the nominal law's weight is 1
        phi1 = np.ones(len(truth.t))
    table = np.hstack([truth.t[:, None], truth.x, estimates.x_hat[:, :2 * joints], truth.rho, rho_hat,
                       truth.theta_ref, truth.tau, phi1[:, None], alarm.astype(float)])
    buffer = io.StringIO()
    np.savetxt(buffer, table, delimiter=",",
               header=",".join(trajectory_columns(joints)) if header else "",
               comments="", fmt="%.12g")
    return buffer.getvalue().encode()


def _bucket(samples: int, points: int) -> int:
    """Samples of a run an :class:`Envelope` keeps two points of."""
    return 1 if samples <= points else -(-samples // (points // 2))


class Envelope:
    """A figure's copy of curves as they stream by, at most ``points`` points each however long
    the run: each bucket of samples is kept as its least and its largest value, at their own
    times in order, so that the noise's band and single spikes survive the decimation (a run of
    at most ``points`` samples is kept whole)."""

    def __init__(self, samples: int, points: int = FIGURE_POINTS):
        self.bucket = _bucket(samples, points)
        self._t, self._values = np.empty(0), None  # samples of the bucket not yet complete
        self._kept = []  # (times, values) of the complete buckets' points, column by column

    def add(self, t: np.ndarray, values: np.ndarray) -> None:
        values = np.reshape(values, (len(t), -1))
        if self._values is not None:
            t, values = np.concatenate([self._t, t]), np.vstack([self._values, values])
        complete = len(t) - len(t) % self.bucket
        self._keep(t[:complete], values[:complete], self.bucket)
        self._t, self._values = t[complete:].copy(), values[complete:].copy()

    def _keep(self, t: np.ndarray, values: np.ndarray, size: int) -> None:
        if not len(t):
            return
        if size == 1:  # a copy: the values are often views of a chunk's whole logs
            self._kept.append((np.repeat(t[:, None], values.shape[1], axis=1), values.copy()))
            return
        buckets = values.reshape(-1, size, values.shape[1])
        low, high = buckets.argmin(axis=1), buckets.argmax(axis=1)
        order = np.stack([np.minimum(low, high), np.maximum(low, high)], axis=1)
        times = t.reshape(-1, size)[np.arange(len(buckets))[:, None, None], order]
        self._kept.append((times.reshape(-1, values.shape[1]),
                           np.take_along_axis(buckets, order, axis=1).reshape(-1, values.shape[1])))

    def curves(self) -> tuple[np.ndarray, np.ndarray]:
        """(times, values), one column a curve: the points kept, the last partial bucket's too."""
        if self._values is not None and len(self._t):
            self._keep(self._t, self._values, len(self._t))
            self._t, self._values = np.empty(0), self._values[:0]
        return np.vstack([t for t, _ in self._kept]), np.vstack([v for _, v in self._kept])


def figure_columns(chunk: Chunk, comparison: bool = False) -> dict[str, np.ndarray]:
    """A chunk's samples of the curves the figures draw, by name (``comparison``: only those of
    a law run beside the main one)."""
    truth, estimates = chunk.truth, chunk.estimates
    nj = truth.rho.shape[1]
    columns = {"theta": truth.x[:, :nj], "error": truth.x[:, :nj] - truth.theta_ref}
    if comparison:
        return columns
    columns.update({
        "position_error": estimates.x_hat[:, :nj] - truth.x[:, :nj],
        "sigma": np.sqrt(truth.measurement),
        "q_hat": np.einsum("kii->ki", estimates.Q_hat)[:, :2 * nj],
        "r_hat": np.einsum("kii->ki", estimates.R_hat),
        "process": truth.process, "measurement": truth.measurement,
        "theta_ref": truth.theta_ref, "tau": truth.tau})
    if estimates.x_hat.shape[1] > 2 * nj:
        columns.update({"rho": truth.rho, "rho_hat": estimates.x_hat[:, 2 * nj:]})
    return columns


class FigureCurves:
    """One run's curves for its figures, by name, each kept by an :class:`Envelope`."""

    def __init__(self, samples: int, comparison: bool = False, points: int = FIGURE_POINTS):
        self.samples, self.comparison, self.points = samples, comparison, points
        self.bucket = _bucket(samples, points)  # samples a bucket of two points stands for
        self.envelopes: dict[str, Envelope] = {}

    def add(self, chunk: Chunk) -> None:
        for name, values in figure_columns(chunk, self.comparison).items():
            if name not in self.envelopes:
                self.envelopes[name] = Envelope(self.samples, self.points)
            self.envelopes[name].add(chunk.truth.t, values)

    def curve(self, name: str, column: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(times, values) of one column of the curves called ``name``."""
        t, values = self.envelopes[name].curves()
        return t[:, column], values[:, column]


#: What a run writes into its folder: anything else there is someone else's, never deleted.
RUN_FILES = ("trajectory.csv", "summary.json")
RUN_FOLDER = "a simulation output folder"  # what the error messages call one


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
    check_replaceable(Path(out_dir), _is_run_folder, RUN_FOLDER)


def simulate_to_folder(engine, config: GeneratorConfig, scenario: Scenario, law: str,
                       estimator: str, threshold: float, *, backend: str, out_dir: str | Path,
                       plots: bool, chunk: int = CHUNK_SAMPLES) -> dict:
    """Run ``scenario`` under ``law`` (or open loop: "feedforward") and write its folder, all
    or nothing: trajectory.csv as the run goes, summary.json, and with ``plots`` figures/*.png
    (of a closed loop, the other laws run on the same seed beside it, chunk for chunk, for the
    figures that compare them). Returns the summary; a run the C stopped has "stopped"."""
    out_dir = Path(out_dir)
    Te = config.discretisation.Te
    samples = _steps(scenario, Te) + 1
    closed_loop = law != "feedforward"
    # written as the run goes (a long run's trajectory is too large for replace_folder's
    # bytes), swapped in when it is done
    with staged_folder(out_dir, _is_run_folder, RUN_FOLDER) as stage:
        summary = RunSummary(scenario, Te, backend=backend, controller=law, estimator=estimator,
                             threshold=threshold, closed_loop=closed_loop, scratch=stage)
        if closed_loop:
            run = closed_loop_chunks(engine, config, scenario, law, estimator, threshold, chunk)
        else:
            run = open_loop_chunks(engine, config, scenario, estimator, chunk)
        others = {other: closed_loop_chunks(engine, config, scenario, other, estimator, threshold,
                                            chunk, keep_states=False)
                  for other in LAWS if plots and closed_loop and other != law}
        curves = FigureCurves(samples) if plots else None
        beside = {other: FigureCurves(samples, comparison=True) for other in others}
        ftc_gap = _FtcGap(scenario.detector.warmup)
        stop = None
        with open(stage / "trajectory.csv", "wb") as trajectory:
            for part in run:
                alarm = chunk_alarms(part, threshold, scenario.detector.warmup)
                trajectory.write(trajectory_csv(part.truth, part.estimates, alarm,
                                                None if part.log is None else part.log.phi1,
                                                header=part.first == 0))
                summary.add(part, alarm)
                parts = {law: part}
                for other, chunks in others.items():
                    parts[other] = next(chunks, None)  # None: that law's run has stopped
                    if parts[other] is not None:
                        beside[other].add(parts[other])
                if curves is not None:
                    curves.add(part)
                ftc_gap.add(parts.get("ntsm-ftc"), parts.get("smc-ftc"))
                stop = part.stop
        result = summary.result(stop)
        (stage / "summary.json").write_bytes((json.dumps(result, indent=2) + "\n").encode())
        if plots:
            from .figures import control_figures, estimation_figures
            figures = estimation_figures(curves, result)
            if closed_loop:
                figures.update(control_figures(curves, beside, result, ftc_gap.largest))
            (stage / "figures").mkdir()
            for name, png in figures.items():
                (stage / "figures" / name).write_bytes(png)
    return result


class _FtcGap:
    """The largest |e_NTSM − e_SMC| of any joint after the warm-up, over the samples both the
    NTSM-FTC and the SM-FTC runs have (None: none): whether their figure's curves can be told
    apart."""

    def __init__(self, warmup: float):
        self.warmup, self.largest = warmup, None

    def add(self, ntsm: Chunk | None, smc: Chunk | None) -> None:
        if ntsm is None or smc is None:
            return
        both = min(len(ntsm.truth.t), len(smc.truth.t))
        after = ntsm.truth.t[:both] >= self.warmup - 1e-12
        if after.any():  # e_NTSM − e_SMC is the angles' difference: one reference
            nj = ntsm.truth.rho.shape[1]
            gap = float(np.max(np.abs(ntsm.truth.x[:both, :nj][after]
                                      - smc.truth.x[:both, :nj][after])))
            self.largest = gap if self.largest is None else max(self.largest, gap)
