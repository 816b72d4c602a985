"""A randomised family of scenarios: what an arm meets beyond the packaged ones.

The packaged scenarios are two fault sequences on one reference at one noise level, and every
setting of the detector could have been chosen on them. A family draws, per run and from the
run's own random stream:

- the reference, per joint: offset, amplitude, frequency, phase and number of harmonics;
- the initial pose (angles and velocities); the filter starts as the base scenario says (the
  paper's x̂0 = 0, P0 = 10 I, Q̂0 = 1e-10 I, R̂0 = 0.01 I);
- 0 to 3 faulty actuators, each once, with a loss and a time between ``fault_after`` past the
  warm-up and ``fault_before`` the end; a fault starts with the previous one (simultaneous)
  with probability ``together``, within ``soon`` s after it with probability
  ``shortly``, else at a time of its own;
- the true noise: Q and R log-uniform in their ranges, then 0 to 2 changes at uniform times,
  each to a level log-uniform within ``process_change`` (``measurement_change``) of the one
  before and within the range;
- optional sensor glitches (spikes of ``spike_sigmas`` σ of the measurement noise in force,
  stuck values and dropouts of up to ``glitch_longest`` s, any channel, after the warm-up).

A campaign spec (:mod:`hrftc_gen.studies.campaign`) with a ``[family]`` table runs one draw per run;
``family_from_table`` reads that table.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..symbolic.model import N_JOINTS
from .scenario import (SENSOR_KINDS, Detector, Fault, NoisePhase, Reference, Scenario,
                       SensorEvent)
from ..tomlfile import TableReader


def _floats(values) -> tuple[float, ...]:
    return tuple(float(v) for v in values)


@dataclass(frozen=True)
class ScenarioFamily:
    """The ranges a family draws from (see the module's docstring)."""

    offset: tuple[float, float] = (-0.5, 0.5)        # rad, the reference's centre
    amplitude: tuple[float, float] = (0.3, 1.0)      # rad
    frequency: tuple[float, float] = (0.3, 1.0)      # Hz
    harmonics: tuple[int, int] = (1, 4)
    pose: float = 0.8                                # rad: initial angles within ±pose
    speed: float = 0.5                               # rad/s: initial velocities within ±speed
    faults: tuple[int, int] = (0, 3)                 # faulty actuators per run
    loss: tuple[float, float] = (0.1, 0.9)
    fault_after: float = 0.2                         # s after the warm-up, at the earliest
    fault_before: float = 1.0                        # s before the end, at the latest
    together: float = 0.2                            # P(a fault starts with the previous one)
    shortly: float = 0.2                             # P(it follows within `soon`)
    soon: float = 0.1                                # s
    process: tuple[float, float] = (1e-9, 1e-4)      # Q / I per sample, log-uniform
    measurement: tuple[float, float] = (1e-6, 1e-4)  # R / I per sample, log-uniform
    noise_changes: tuple[int, int] = (0, 2)
    process_change: float = 1e4                      # largest factor of one change of Q
    measurement_change: float = 1e2                  # ... of R
    glitches: tuple[int, int] = (0, 0)               # sensor glitches per run
    glitch_longest: float = 0.1                      # s
    spike_sigmas: float = 10.0

    def draw(self, base: Scenario, rng: np.random.Generator, name: str, seed: int) -> Scenario:
        """One scenario of the family on ``base``'s duration, warm-up and filter start."""
        duration, warmup, nj = base.duration, base.detector.warmup, base.joints
        reference = Reference(
            offset=_floats(rng.uniform(*self.offset, nj)),
            amplitude=_floats(rng.uniform(*self.amplitude, nj)),
            frequency=_floats(rng.uniform(*self.frequency, nj)),
            phase=_floats(rng.uniform(0.0, 2 * np.pi, nj)),
            harmonics=tuple(int(h) for h in rng.integers(self.harmonics[0],
                                                         self.harmonics[1] + 1, nj)))
        x0 = _floats(rng.uniform(-self.pose, self.pose, nj)) + _floats(
            rng.uniform(-self.speed, self.speed, nj))
        scenario = dataclasses.replace(
            base, name=name, seed=seed, reference=reference, x0=x0,
            noise=self._noise(rng, duration), faults=self._faults(rng, warmup, duration, nj),
            sensors=(), detector=Detector(base.detector.threshold, warmup))
        return self._with_glitches(scenario, rng) if self.glitches[1] else scenario

    def _faults(self, rng, warmup: float, duration: float, joints: int) -> tuple[Fault, ...]:
        count = int(rng.integers(self.faults[0], self.faults[1] + 1))
        actuators = rng.permutation(joints)[:count] + 1
        earliest, latest = warmup + self.fault_after, duration - self.fault_before
        faults, previous = [], None
        for actuator in actuators:
            kind = rng.uniform()
            if previous is not None and kind < self.together:
                time = previous
            elif previous is not None and kind < self.together + self.shortly:
                time = min(latest, previous + rng.uniform(0.0, self.soon))
            else:
                time = rng.uniform(earliest, latest)
            time = round(float(time), 3)  # on the sample grid of Te = 1 ms and coarser
            faults.append(Fault(int(actuator), time, round(float(rng.uniform(*self.loss)), 4)))
            previous = time
        return tuple(sorted(faults, key=lambda f: (f.time, f.actuator)))

    def _noise(self, rng, duration: float) -> tuple[NoisePhase, ...]:
        def log_uniform(low, high):
            return float(np.exp(rng.uniform(np.log(low), np.log(high))))

        q, r = log_uniform(*self.process), log_uniform(*self.measurement)
        phases = [NoisePhase(0.0, q, r)]
        count = int(rng.integers(self.noise_changes[0], self.noise_changes[1] + 1))
        for start in sorted(rng.uniform(0.0, duration, count)):
            q = log_uniform(max(self.process[0], q / self.process_change),
                            min(self.process[1], q * self.process_change))
            r = log_uniform(max(self.measurement[0], r / self.measurement_change),
                            min(self.measurement[1], r * self.measurement_change))
            phases.append(NoisePhase(round(float(start), 3), q, r))
        return tuple(phases)

    def _with_glitches(self, scenario: Scenario, rng) -> Scenario:
        count = int(rng.integers(self.glitches[0], self.glitches[1] + 1))
        events = []
        for _ in range(count):
            kind = SENSOR_KINDS[int(rng.integers(len(SENSOR_KINDS)))]
            channel = int(rng.integers(2 * scenario.joints)) + 1
            time = round(float(rng.uniform(scenario.detector.warmup, scenario.duration)), 3)
            length = round(float(rng.uniform(0.001, self.glitch_longest)), 3)
            _, r = scenario.noise_levels(np.array([time]))
            size = (float(self.spike_sigmas * np.sqrt(r[0]) * rng.choice((-1.0, 1.0)))
                    if kind == "spike" else 0.0)
            events.append(SensorEvent(kind, channel, time, length, size))
        return dataclasses.replace(scenario, sensors=tuple(events))


def family_from_table(table: TableReader, duration: float, warmup: float) -> ScenarioFamily:
    """The ``[family]`` table of a campaign spec, checked: every key optional."""
    d = ScenarioFamily()
    table.reject_unknown([f.name for f in dataclasses.fields(ScenarioFamily)])

    def interval(name, low, high, *, positive=False):
        value = table.vector(name, getattr(d, name), size=2, low=low, high=high)
        if value[0] > value[1] or (positive and value[0] <= 0):
            raise table.fail(name, f"[low, high] with {'0 < ' if positive else ''}low <= high")
        return value

    def counts(name, high):
        value = table.integers(name, getattr(d, name), size=2, low=0, high=high)
        if value[0] > value[1]:
            raise table.fail(name, f"[least, most] with least <= most, each in 0..{high}")
        return value

    family = ScenarioFamily(
        offset=interval("offset", -np.pi, np.pi),
        amplitude=interval("amplitude", 0.0, np.pi),
        frequency=interval("frequency", 0.0, 10.0),
        harmonics=counts("harmonics", 20),
        pose=table.number("pose", d.pose, low=0.0, high=np.pi),
        speed=table.number("speed", d.speed, low=0.0, high=10.0),
        faults=counts("faults", N_JOINTS),
        loss=interval("loss", 0.0, 0.999),
        fault_after=table.number("fault_after", d.fault_after, low=0.0),
        fault_before=table.number("fault_before", d.fault_before, low=0.0),
        together=table.number("together", d.together, low=0.0, high=1.0),
        shortly=table.number("shortly", d.shortly, low=0.0, high=1.0),
        soon=table.number("soon", d.soon, low=0.0, high=10.0),
        process=interval("process", 0.0, 1.0, positive=True),
        measurement=interval("measurement", 1e-12, 1.0, positive=True),
        noise_changes=counts("noise_changes", 100),
        process_change=table.number("process_change", d.process_change, low=1.0),
        measurement_change=table.number("measurement_change", d.measurement_change, low=1.0),
        glitches=counts("glitches", 10_000),
        glitch_longest=table.number("glitch_longest", d.glitch_longest, low=0.001, high=duration),
        spike_sigmas=table.number("spike_sigmas", d.spike_sigmas, low=0.0, high=1e3))
    if family.harmonics[0] < 1:
        raise table.fail("harmonics", "[least, most] with 1 <= least <= most")
    if family.together + family.shortly > 1:
        raise InputError(f"{table.where}: {table.key('together')}, {table.key('shortly')}:"
                         f" expected probabilities summing to at most 1, got"
                         f" {family.together:g} + {family.shortly:g}")
    if family.faults[1] and not warmup + family.fault_after <= duration - family.fault_before:
        raise InputError(f"{table.where}: {table.key('fault_after')}, {table.key('fault_before')}:"
                         f" expected a fault window inside the run (warm-up {warmup:g} s +"
                         f" {family.fault_after:g} s to {duration:g} s - {family.fault_before:g} s)")
    return family
