"""Scenario files: what a simulation runs, read and checked, and the packaged ones.

    name = "example"
    duration = 10.0            # s
    seed = 7
    [plant]
    x0 = [-0.5, -0.5, -0.5, -0.5, -0.5, -0.5]
    [reference]                # θd,j(t) = offset + amplitude · s(2π f t + phase), per joint
    offset = [0.0, 0.0, 0.0]
    amplitude = [0.8, 0.8, 0.8]    # rad
    frequency = [0.8, 0.6, 0.8]    # Hz
    phase = [0.0, 0.0, 0.0]        # rad
    harmonics = 4              # odd harmonics of a wave whose acceleration is square (or 3)
    [[noise]]                  # true noise, piecewise constant from `start` on
    start = 0.0
    process = 1e-5             # Q = process · I
    measurement = 1e-5         # R = measurement · I
    [[faults]]
    actuator = 1               # 1-based
    time = 3.0                 # s
    loss = 0.3                 # ρj after `time`
    [filter]
    x0 = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]   # initial estimate (losses start at 0)
    P0 = 10.0                  # initial P = P0 · I
    Q0 = 1e-10                 # initial Q̂ = Q0 · I
    R0 = 0.01                  # initial R̂ = R0 · I
    [detector]
    threshold = 0.05           # alarm when the residual exceeds it (default: calibrated)
    warmup = 2.0               # s during which the filter converges and no alarm is raised
    [[sensors]]                # sensor glitches (beyond the paper, which has none)
    kind = "spike"             # "spike": add `size`; "stuck": hold what it delivered at `time`;
                               # "dropout": deliver NaN (nothing)
    channel = 2                # 1-based in y = [θ1, θ2, θ3, ω1, ω2, ω3]
    time = 2.5                 # s
    duration = 0.05            # s (0.05: 50 samples at Te = 1 ms)
    size = 0.0316              # spike only: rad or rad/s added (here 10σ of R = 1e-5)

The reference is smooth (a finite sum of sines) and, with ``harmonics`` > 1, keeps its
acceleration, and so the torque, away from zero most of the time: a loss is only observable
while its actuator pushes (docs/estimation.md, "The reference trajectory"), joint 1 above all,
which feels no gravity.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..symbolic.contract import INITIAL_COVARIANCE, INITIAL_MEASUREMENT_NOISE, INITIAL_PROCESS_NOISE
from ..errors import InputError
from ..symbolic.model import N_JOINTS, N_STATES
from ..tomlfile import TableReader, load_packaged_or_file

PACKAGED = ("paper-table2", "paper-table4", "paper-unknown-noise", "paper-varying-noise",
            "paper-table2-glitches")


@dataclass(frozen=True)
class Reference:
    offset: tuple[float, ...] = (0.0,) * N_JOINTS
    amplitude: tuple[float, ...] = (0.8, 0.8, 0.8)
    frequency: tuple[float, ...] = (0.8, 0.6, 0.8)
    phase: tuple[float, ...] = (0.0,) * N_JOINTS
    harmonics: tuple[int, ...] = (4,) * N_JOINTS

    @classmethod
    def sized(cls, joints: int) -> Reference:
        """The default reference on an arm of ``joints`` (the A465's three repeated)."""
        d = cls()
        return cls(offset=(0.0,) * joints,
                   amplitude=tuple(d.amplitude[j % len(d.amplitude)] for j in range(joints)),
                   frequency=tuple(d.frequency[j % len(d.frequency)] for j in range(joints)),
                   phase=(0.0,) * joints, harmonics=(4,) * joints)

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """θd, θ̇d, θ̈d at times ``t``, each of shape (len(t), n joints).

        s(φ) = Σ_{k odd ≤ 2H−1} sin(kφ)/k³, scaled to peak 1: for large H a parabolic wave,
        whose second derivative is a square wave (constant |θ̈d| between reversals); H = 1 is
        a sine.
        """
        t = np.asarray(t, dtype=float)
        joints = len(self.amplitude)
        theta, omega, alpha = (np.zeros((t.size, joints)) for _ in range(3))
        for j in range(joints):
            k = np.arange(1, 2 * self.harmonics[j], 2, dtype=float)
            scale = 1.0 / np.sum((-1.0) ** ((k - 1) // 2) / k ** 3)  # s(π/2) = 1
            w = 2 * np.pi * self.frequency[j]
            phi = np.outer(w * t + self.phase[j], k)
            a = self.amplitude[j] * scale
            theta[:, j] = self.offset[j] + a * np.sum(np.sin(phi) / k ** 3, axis=1)
            omega[:, j] = a * w * np.sum(np.cos(phi) / k ** 2, axis=1)
            alpha[:, j] = -a * w * w * np.sum(np.sin(phi) / k, axis=1)
        return theta, omega, alpha


@dataclass(frozen=True)
class NoisePhase:
    start: float
    process: float
    measurement: float


@dataclass(frozen=True)
class Fault:
    actuator: int  # 1-based
    time: float
    loss: float


@dataclass(frozen=True)
class FilterStart:
    x0: tuple[float, ...] = (0.0,) * N_STATES
    P0: float = 10.0
    Q0: float = 1e-10
    R0: float = 0.01


@dataclass(frozen=True)
class Detector:
    threshold: float | None = None  # None: the calibrated threshold
    warmup: float = 2.0


SENSOR_KINDS = ("spike", "stuck", "dropout")


@dataclass(frozen=True)
class SensorEvent:
    kind: str     # one of SENSOR_KINDS
    channel: int  # 1-based in y = [θ; ω]
    time: float
    duration: float
    size: float = 0.0  # spike only

    def active(self, t: float) -> bool:
        return self.time - 1e-12 <= t < self.time + self.duration - 1e-12


def glitched_noise(events: tuple[SensorEvent, ...], t: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The measurement noise ``v`` (len(t), 6) at times ``t`` with the sensor events applied, in
    the file's order: a spike adds its size, a dropout makes the channel NaN (nothing
    delivered), a stuck sensor makes it +Inf, which :func:`sensor_reading` reads as "the
    channel's previous reading again", at every active sample after ``time`` (so the sensor
    holds what it delivered at the last sample at or before ``time``). The batch engine reads
    +Inf and NaN the same way."""
    v = np.array(v, dtype=float)
    t = np.asarray(t, dtype=float)
    for event in events:
        on = (t >= event.time - 1e-12) & (t < event.time + event.duration - 1e-12)
        c = event.channel - 1
        if event.kind == "spike":
            v[on, c] += event.size
        elif event.kind == "dropout":
            v[on, c] = np.nan
        else:
            v[on & (t > event.time + 1e-12), c] = np.inf
    return v


def sensor_reading(last: np.ndarray, x: np.ndarray, v: np.ndarray) -> np.ndarray:
    """What the sensors deliver for the arm's state ``x`` and the (glitched) noise ``v``:
    x + v, and where v is +Inf (a stuck sensor) the previous reading ``last`` (NaN before the
    first: nothing delivered)."""
    return np.where(np.isposinf(v), last, x + v)


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str = ""
    duration: float = 10.0
    seed: int = 7
    x0: tuple[float, ...] = (-0.5,) * N_STATES
    reference: Reference = field(default_factory=Reference)
    noise: tuple[NoisePhase, ...] = (NoisePhase(0.0, 1e-5, 1e-5),)
    faults: tuple[Fault, ...] = ()
    filter: FilterStart = field(default_factory=FilterStart)
    detector: Detector = field(default_factory=Detector)
    sensors: tuple[SensorEvent, ...] = ()

    @property
    def joints(self) -> int:
        """The arm's joints the scenario is written for (the A465's 3 by default)."""
        return len(self.x0) // 2

    def for_joints(self, joints: int) -> Scenario:
        """The scenario as a family's base on an arm of ``joints``: its duration, seed, noise,
        filter start (x̂0 = 0) and detector, the default pose and reference of that size, no
        fault and no sensor event (a family draws those)."""
        if joints == self.joints:
            return self
        return dataclasses.replace(
            self, x0=(-0.5,) * 2 * joints, reference=Reference.sized(joints), faults=(),
            sensors=(), filter=dataclasses.replace(self.filter, x0=(0.0,) * 2 * joints))

    def losses(self, t: np.ndarray) -> np.ndarray:
        """True ρ at times ``t``, shape (len(t), n joints)."""
        rho = np.zeros((np.size(t), self.joints))
        for fault in sorted(self.faults, key=lambda f: f.time):
            rho[np.asarray(t) >= fault.time - 1e-12, fault.actuator - 1] = fault.loss
        return rho

    def noise_levels(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(process, measurement) variances in force at times ``t``."""
        t = np.asarray(t)
        q, r = np.empty(t.size), np.empty(t.size)
        for phase in sorted(self.noise, key=lambda p: p.start):
            on = t >= phase.start - 1e-12
            q[on], r[on] = phase.process, phase.measurement
        return q, r

    def fault_of(self, actuator: int) -> Fault | None:
        """The first fault of ``actuator`` (1-based), if any."""
        own = [f for f in self.faults if f.actuator == actuator]
        return min(own, key=lambda f: f.time) if own else None


TOP_KEYS = ("name", "description", "duration", "seed", "plant", "reference", "noise", "faults",
            "filter", "detector", "sensors")


def scenario_from_dict(data: dict, where: str, joints: int = N_JOINTS) -> Scenario:
    """Check ``data`` (a parsed TOML document) and build the scenario for an arm of ``joints``:
    its vectors are of that size (the defaults repeat the A465's)."""
    root = TableReader(data, where)
    root.reject_unknown(TOP_KEYS)
    name = root.output_name(Path(where).stem)
    description = data.get("description", "")
    if not isinstance(description, str):
        raise root.fail("description", "a string")
    # at least one sample of the longest Te a config may set (10 ms)
    duration = root.number("duration", 10.0, low=0.01, high=3600.0)
    seed = root.integer("seed", 7, low=0, high=2 ** 32 - 1)

    plant = root.sub("plant")
    plant.reject_unknown(("x0",))
    x0 = plant.vector("x0", (-0.5,) * 2 * joints, size=2 * joints, low=-100.0, high=100.0)

    ref = root.sub("reference")
    ref.reject_unknown(("offset", "amplitude", "frequency", "phase", "harmonics"))
    d = Reference.sized(joints)
    reference = Reference(
        offset=ref.vector("offset", d.offset, size=joints, low=-np.pi, high=np.pi),
        amplitude=ref.vector("amplitude", d.amplitude, size=joints, low=0.0, high=np.pi),
        frequency=ref.vector("frequency", d.frequency, size=joints, low=0.0, high=10.0),
        phase=ref.vector("phase", d.phase, size=joints, low=-10.0, high=10.0),
        harmonics=(ref.integers("harmonics", d.harmonics, size=joints, low=1, high=20)
                   if isinstance(ref.table.get("harmonics"), list)
                   else (ref.integer("harmonics", d.harmonics[0], low=1, high=20),) * joints))

    noise = tuple(_noise_phase(TableReader(entry, where, f"noise[{i}]."))
                  for i, entry in enumerate(_array_of_tables(root, "noise", [{}])))
    if not any(phase.start == 0.0 for phase in noise):
        raise InputError(f"{where}: noise: expected a phase with start = 0.0")
    faults = tuple(_fault(TableReader(entry, where, f"faults[{i}]."), duration, joints)
                   for i, entry in enumerate(_array_of_tables(root, "faults", [])))

    fil = root.sub("filter")
    fil.reject_unknown(("x0", "P0", "Q0", "R0"))
    f = FilterStart()
    filter_start = FilterStart(
        x0=fil.vector("x0", (0.0,) * 2 * joints, size=2 * joints, low=-100.0, high=100.0),
        # what the C's hrftc_init accepts
        P0=fil.number("P0", f.P0, low=INITIAL_COVARIANCE.low, high=INITIAL_COVARIANCE.high),
        Q0=fil.number("Q0", f.Q0, low=INITIAL_PROCESS_NOISE.low,
                      high=INITIAL_PROCESS_NOISE.high),
        R0=fil.number("R0", f.R0, low=INITIAL_MEASUREMENT_NOISE.low,
                      high=INITIAL_MEASUREMENT_NOISE.high))

    det = root.sub("detector")
    det.reject_unknown(("threshold", "warmup"))
    threshold = (det.number("threshold", 0.0, low=0.0, low_open=True, high=1.0)
                 if "threshold" in det.table else None)
    detector = Detector(threshold, det.number("warmup", Detector.warmup, low=0.0, high=duration))
    sensors = tuple(_sensor_event(TableReader(entry, where, f"sensors[{i}]."), duration, joints)
                    for i, entry in enumerate(_array_of_tables(root, "sensors", [])))
    return Scenario(name, description, duration, seed, x0, reference, noise, faults,
                    filter_start, detector, sensors)


def _array_of_tables(root: TableReader, name: str, default: list) -> list:
    value = root.table.get(name, default)
    if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
        raise root.fail(name, f"an array of tables ([[{name}]])")
    return value


def _noise_phase(table: TableReader) -> NoisePhase:
    table.reject_unknown(("start", "process", "measurement"))
    return NoisePhase(table.number("start", 0.0, low=0.0),
                      table.number("process", 1e-5, low=0.0, high=1.0),
                      table.number("measurement", 1e-5, low=0.0, high=1.0))


def _fault(table: TableReader, duration: float, joints: int) -> Fault:
    table.reject_unknown(("actuator", "time", "loss"))
    for key in ("actuator", "time", "loss"):
        if key not in table.table:
            raise InputError(f"{table.where}: {table.key(key)}: missing (every fault needs"
                             " actuator, time and loss)")
    actuator = table.integer("actuator", 1, low=1, high=joints)
    time = table.number("time", 0.0, low=0.0, high=duration)
    loss = table.number("loss", 0.0, low=0.0)
    if loss >= 1.0:
        raise table.fail("loss", "a number in [0, 1)")
    return Fault(actuator, time, loss)


def _sensor_event(table: TableReader, duration: float, joints: int) -> SensorEvent:
    table.reject_unknown(("kind", "channel", "time", "duration", "size"))
    for key in ("kind", "channel", "time", "duration"):
        if key not in table.table:
            raise InputError(f"{table.where}: {table.key(key)}: missing (every sensor event needs"
                             " kind, channel, time and duration)")
    kind = table.table["kind"]
    if kind not in SENSOR_KINDS:
        raise table.fail("kind", "one of " + ", ".join(f'"{k}"' for k in SENSOR_KINDS))
    if kind == "spike" and "size" not in table.table:
        raise InputError(f"{table.where}: {table.key('size')}: missing (a spike needs a size)")
    if kind != "spike" and "size" in table.table:
        raise InputError(f"{table.where}: {table.key('size')}: only a spike has a size")
    return SensorEvent(kind, table.integer("channel", 1, low=1, high=2 * joints),
                       table.number("time", 0.0, low=0.0, high=duration),
                       table.number("duration", 0.0, low=0.0, low_open=True, high=duration),
                       table.number("size", 0.0, low=-100.0, high=100.0))


def load_scenario(name_or_path: str | Path, joints: int = N_JOINTS) -> Scenario:
    """A packaged scenario by name (``paper-table2`` ...) or a TOML file by path, for an arm
    of ``joints`` (the packaged ones are the A465's: three)."""
    return scenario_from_dict(*load_packaged_or_file(str(name_or_path), "scenarios", PACKAGED,
                                                     "scenario"), joints)
