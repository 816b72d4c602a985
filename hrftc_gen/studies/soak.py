"""Soak: the closed loop for a long time under random faults, noise changes and sensor glitches,
watched for numerical health rather than recorded (an hour is 3.6 million samples).

The run is a scenario drawn from a seed (:func:`soak_scenario`), advanced by the same
:class:`~hrftc_gen.run.sim.ClosedLoop` as ``simulate``, in chunks whose noise is drawn chunk by
chunk. What is kept: counts of the guards by kind and of the gated and missing measurement
channels, the least eigenvalue of P and its asymmetry (checked every ``check_every`` samples),
any non-finite value, the loss estimates' error once they have settled, the tracking error, the
alarms on healthy actuators.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from ..symbolic.config import GeneratorConfig
from ..symbolic.model import N_JOINTS
from ..run.scenario import Fault, NoisePhase, Scenario, SensorEvent, glitched_noise
from ..run.sim import ClosedLoop, controller_step

#: ρ̂ is judged this long after the last change of its actuator's loss or of the noise (s), and
#: after the detector's warm-up.
SETTLE = 1.0


@dataclass(frozen=True)
class SoakPlan:
    """How often things happen in a soak (mean times between events, s) and how large."""

    fault_every: float = 40.0     # a loss appears (size in `losses`) or is repaired
    losses: tuple[float, float] = (0.2, 0.9)
    noise_every: float = 60.0     # both noise levels change, log-uniformly in `noise_levels`
    noise_levels: tuple[float, float] = (1e-6, 1e-5)  # up to the paper's, which calibrated the
                                                      # detector's threshold
    glitch_every: float = 5.0     # a sensor spike, stuck value or dropout on a random channel
    glitch_longest: float = 0.1   # s
    spike_sigmas: float = 10.0    # a spike's size, in σ of the measurement noise in force
    # Velocity spikes within a loss's reach look like a loss jump to the filter (its first sign
    # is a burst of velocity innovations): False draws spikes on the angle channels only.
    velocity_spikes: bool = True


def soak_scenario(duration: float, seed: int, plan: SoakPlan = SoakPlan(),
                  joints: int = N_JOINTS) -> Scenario:
    """A scenario of ``duration`` s whose faults, noise phases and sensor glitches are drawn from
    ``seed``: the paper-table2 reference and start (their sizes for an arm of ``joints``), no
    event in the first 3 s (warm-up)."""
    rng = np.random.default_rng([seed, 5])
    faults, noise, sensors = [], [NoisePhase(0.0, 1e-5, 1e-5)], []
    loss = [0.0] * joints
    t = 3.0 + rng.exponential(plan.fault_every)
    while t < duration:
        j = int(rng.integers(joints))
        loss[j] = 0.0 if loss[j] > 0 and rng.random() < 0.5 else float(rng.uniform(*plan.losses))
        faults.append(Fault(j + 1, round(t, 3), loss[j]))
        t += rng.exponential(plan.fault_every)
    t = 3.0 + rng.exponential(plan.noise_every)
    while t < duration:
        low, high = np.log10(plan.noise_levels)
        noise.append(NoisePhase(round(t, 3), float(10 ** rng.uniform(low, high)),
                                float(10 ** rng.uniform(low, high))))
        t += rng.exponential(plan.noise_every)
    levels = {p.start: p.measurement for p in noise}
    t = 3.0 + rng.exponential(plan.glitch_every)
    while t < duration:
        kind = ("spike", "stuck", "dropout")[int(rng.integers(3))]
        length = round(float(rng.uniform(0.001, plan.glitch_longest)), 3)
        sigma = np.sqrt(levels[max(s for s in levels if s <= t)])
        size = float(plan.spike_sigmas * sigma * rng.choice((-1.0, 1.0))) if kind == "spike" else 0.0
        channel = int(rng.integers(2 * joints)) + 1
        if kind == "spike" and not plan.velocity_spikes and channel > joints:
            channel -= joints  # the same draws, moved to the joint's angle
        sensors.append(SensorEvent(kind, channel, round(t, 3), length, size))
        t += rng.exponential(plan.glitch_every)
    return dataclasses.replace(
        Scenario(name=f"soak-{seed}", description=f"{duration:g} s of random events",
                 duration=duration, seed=seed).for_joints(joints),
        faults=tuple(faults), noise=tuple(noise), sensors=tuple(sensors))


def soak(engine, config: GeneratorConfig, duration: float, seed: int, *, threshold: float,
         law: str = "hrftc", estimator: str = "ajukf", plan: SoakPlan = SoakPlan(),
         chunk: float = 10.0, check_every: int = 100, progress=None) -> dict:
    """Run the soak and return its report (plain values, for JSON)."""
    scenario = soak_scenario(duration, seed, plan, config.n_joints)
    step = controller_step(config, estimator)
    nj = step.nj
    nx = 2 * nj
    # where each log lies in the step's outputs (after the next state and the torque)
    output_at = {name: i + 2 for i, (name, _) in enumerate(step.log_outputs)}
    Te, n = config.discretisation.Te, step.filter.n
    parts = step.offsets()
    loop = ClosedLoop(engine, step, scenario, law, threshold)
    rng = np.random.default_rng([seed, 7])
    steps = int(round(duration / Te))
    per_chunk = max(1, int(round(chunk / Te)))
    changes = [np.array(sorted({0.0} | {f.time for f in scenario.faults if f.actuator == j + 1}))
               for j in range(nj)]
    noise_changes = np.array(sorted(p.start for p in scenario.noise))
    guards = np.zeros(2)
    gated, missing = np.zeros(nx, dtype=int), np.zeros(nx, dtype=int)
    nonfinite = 0
    min_eig, max_asym = np.inf, 0.0
    worst_loss, worst_loss_at, judged = 0.0, None, 0  # judged: samples of a settled ρ̂j
    worst_tracking, squares, counted = 0.0, 0.0, 0
    healthy_alarms = 0
    worst_jump, worst_jump_at = 0.0, None  # the largest loss jump on a healthy actuator
    started = time.perf_counter()
    previous = np.zeros(nj)  # ρ̂ at the sample before a chunk
    for first in range(0, steps + 1, per_chunk):
        k = np.arange(first, min(first + per_chunk, steps + 1))
        t = k * Te
        refs = scenario.reference.evaluate(t)
        rho = scenario.losses(t)
        q, r = scenario.noise_levels(t)
        w = np.sqrt(q)[:, None] * rng.standard_normal((len(k), nx))
        v = glitched_noise(scenario.sensors, t,
                           np.sqrt(r)[:, None] * rng.standard_normal((len(k), nx)))
        x = np.empty((len(k), nx))
        rho_hat = np.full((len(k), nj), np.nan)
        alarm = np.zeros((len(k), nj), dtype=bool)
        jumped = np.zeros((len(k), nj), dtype=bool)
        for i, ti in enumerate(t):
            x[i], _, out = loop.sample((refs[0][i], refs[1][i], refs[2][i]), rho[i],
                                       w[i] if k[i] < steps else None, v[i])
            state = out[0]
            if not (np.all(np.isfinite(state)) and np.all(np.isfinite(out[1]))):
                nonfinite += 1
                continue
            guards += out[output_at["guards"]]
            flags = out[output_at["gated"]]
            gated += flags == 1
            missing += flags == 2
            if k[i] % check_every == 0:
                P = state[parts["P"]].reshape(n, n, order="F")
                max_asym = max(max_asym, float(np.abs(P - P.T).max() / np.abs(P).max()))
                min_eig = min(min_eig, float(np.linalg.eigvalsh(0.5 * (P + P.T))[0]))
            rho_hat[i] = out[output_at["rho_hat"]]
            alarm[i] = out[output_at["alarm"]] > 0.5
            jumped[i] = out[output_at["jumps"]] > 0.5
        # ρ̂j is judged from SETTLE after the last change of ρj or of the noise, past the warm-up.
        noise_since = noise_changes[np.searchsorted(noise_changes, t + 1e-12, side="right") - 1]
        for j in range(nj):
            since = changes[j][np.searchsorted(changes[j], t + 1e-12, side="right") - 1]
            settled = t >= np.maximum(np.maximum(since, noise_since) + SETTLE,
                                      scenario.detector.warmup)
            error = np.where(settled, np.abs(rho_hat[:, j] - rho[:, j]), 0.0)
            judged += int(np.sum(settled))
            if np.nanmax(error, initial=0.0) > worst_loss:
                at = int(np.nanargmax(error))
                worst_loss, worst_loss_at = float(error[at]), float(t[at])
            healthy_alarms += int(np.sum(alarm[:, j] & (rho[:, j] == 0.0) & (t >= since + SETTLE)))
            # A false jump moves ρ̂ of a healthy actuator away from 0 (a repair's jump brings it
            # back): by how much, from the sample before (or the chunk's last).
            before = np.concatenate([[previous[j]], rho_hat[:-1, j]])
            sizes = np.where(jumped[:, j] & (rho[:, j] == 0.0),
                             np.abs(rho_hat[:, j]) - np.abs(before), 0)
            if np.nanmax(sizes, initial=0.0) > worst_jump:
                at = int(np.nanargmax(sizes))
                worst_jump, worst_jump_at = float(sizes[at]), float(t[at])
        previous = rho_hat[-1].copy()
        tracked = t >= scenario.detector.warmup
        e = x[tracked, :nj] - refs[0][tracked]
        if e.size:
            worst_tracking = max(worst_tracking, float(np.abs(e).max()))
            squares += float(np.sum(e ** 2))
            counted += e.size
        if progress is not None:
            progress(min(first + per_chunk, steps + 1), steps + 1)
    return {
        "duration": duration, "seed": seed, "law": law, "estimator": estimator,
        "velocity_spikes": plan.velocity_spikes, "noise_levels": list(plan.noise_levels),
        "threshold": threshold, "steps": steps + 1,
        "wall_time_s": round(time.perf_counter() - started, 1),
        "events": {"faults": len(scenario.faults), "noise_changes": len(scenario.noise) - 1,
                   "sensor_glitches": len(scenario.sensors)},
        "nonfinite_samples": nonfinite,
        "guards": {"cholesky_P": int(guards[0]), "cholesky_Pyy": int(guards[1]),
                   "gated": [int(g) for g in gated], "not_delivered": [int(m) for m in missing]},
        "P": {"min_eigenvalue": min_eig, "max_relative_asymmetry": max_asym,
              "positive_definite": bool(min_eig > 0 and nonfinite == 0),
              "checked_every": check_every},
        # null: a run too short to have a settled estimate or a sample after the warm-up
        "loss_error_after_settling": {"max": worst_loss if judged else None, "at": worst_loss_at,
                                      "settle": SETTLE},
        "tracking_error": {"max": worst_tracking if counted else None,
                           "rms": float(np.sqrt(squares / counted)) if counted else None},
        "alarm_samples_on_healthy_actuators": healthy_alarms,
        "largest_jump_on_healthy_actuator": {"size": worst_jump, "at": worst_jump_at},
    }
