"""The input contract of the generated entry points: what value each input may take.

A value outside its range is not a state the arm or the filter can be in (an angle of 1e6 rad,
a negative variance, a loss of 50): the C rejects it with ``HRFTC_ERR_INPUT_RANGE`` before any
arithmetic, and leaves the caller's outputs and state as they were. The ranges are generous on
purpose: they catch corrupted and absurd values, not unusual ones, and everything a run of the
filter or the controller can produce stays well inside them (the soak checks that).

One :class:`Accepted` per named signal; an input made of parts (the controller's state) is a
sequence of ``(size, Accepted)`` segments. The filter reads :func:`measurement_limits` too: a
measurement channel beyond its limit, or NaN, is a channel the sensor did not deliver.
"""

from __future__ import annotations

from dataclasses import dataclass

ANGLE_LIMIT = 1e4              # rad: joint 1 may turn freely in an open-loop simulation
VELOCITY_LIMIT = 1e3           # rad/s: the A465's joints move at a few rad/s
ACCELERATION_LIMIT = 1e4       # rad/s²
TORQUE_LIMIT = 1e4             # in the identified model's units (a run peaks near 120)
LOSS_LOW, LOSS_HIGH = -1e3, 1e3  # estimates leave [0, 1] (by ±11 as a filter converges from P0 = 10)
COVARIANCE_LIMIT = 1e6         # largest |entry| of a covariance
MEMORY_LIMIT = 1e12            # |entry| of the filter's adaptation memory (moments, evidence)
COUNT_LIMIT = 1e15             # steps counted in a double, exactly (< 2⁵³)


@dataclass(frozen=True)
class Accepted:
    """Each element within [low, high]; ``square`` = n > 0: an n×n covariance, column-major,
    whose diagonal must also be ≥ 0; ``choices``: only these exact values (a mode, a flag)."""

    low: float
    high: float
    square: int = 0
    choices: tuple[float, ...] = ()
    nan_is_missing: bool = False  # a measurement: NaN marks a channel not delivered
    kind: str = ""  # what the values are, for the fuzz driver's adversarial values ("loss")

    def describe(self) -> str:
        if self.choices:
            return "one of " + ", ".join(f"{c:g}" for c in self.choices)
        text = f"in [{self.low:g}, {self.high:g}]"
        if self.square:
            text += ", diagonal >= 0"
        if self.nan_is_missing:
            text += " or NaN (not measured)"
        return text


ANGLES = Accepted(-ANGLE_LIMIT, ANGLE_LIMIT)
VELOCITIES = Accepted(-VELOCITY_LIMIT, VELOCITY_LIMIT)
ACCELERATIONS = Accepted(-ACCELERATION_LIMIT, ACCELERATION_LIMIT)
TORQUES = Accepted(-TORQUE_LIMIT, TORQUE_LIMIT)
LOSSES = Accepted(LOSS_LOW, LOSS_HIGH, kind="loss")
MEMORY = Accepted(-MEMORY_LIMIT, MEMORY_LIMIT)
COUNT = Accepted(0.0, COUNT_LIMIT)
#: The initial P0, Q0, R0: below 1e-12 (the noise estimates' own floor) the filter's gains and
#: normalised statistics overflow within a hundred steps (P0 = 1e-25, R0 = 1e-188 gave NaN).
#: Above: Q0 is also the losses' random-walk variance per sample, which the filter keeps; from
#: Q0 = 1 on, three of its standard deviations exceed any threshold and no fault is ever
#: detected (at 1e-2 detection was 90 ms late). An R0 of 1e4 rad² let the arm wander by 1.4
#: rad. So Q0 up to 1e-4 (the largest process noise the scenario family draws) and R0 up to 1
#: (a standard deviation of 1 rad), where the closed loop holds its tracking and detections.
INITIAL_COVARIANCE = Accepted(1e-12, COVARIANCE_LIMIT)
INITIAL_PROCESS_NOISE = Accepted(1e-12, 1e-4)
INITIAL_MEASUREMENT_NOISE = Accepted(1e-12, 1.0)
THRESHOLD = Accepted(1e-30, 1.0)  # > 0 in single precision too (1e-300 rounds to 0.0f)
WARMUP = Accepted(0.0, 1e6)  # s
FLAG = Accepted(0.0, 1.0, choices=(0.0, 1.0))
#: hrftc_step's marks of what in a state is usable: 1 or 0, checked as a range (a choice per
#: entry of a 400-entry mask costs more than the recovery it guards).
MASK = Accepted(0.0, 1.0)


def covariance(n: int) -> Accepted:
    return Accepted(-COVARIANCE_LIMIT, COVARIANCE_LIMIT, square=n)


def law_choice(count: int) -> Accepted:
    return Accepted(0.0, count - 1.0, choices=tuple(float(i) for i in range(count)))


def measurement_limits(angles: int, velocities: int) -> tuple[float, ...]:
    return (ANGLE_LIMIT,) * angles + (VELOCITY_LIMIT,) * velocities


def measurements(angles: int, velocities: int) -> tuple[tuple[int, Accepted], ...]:
    missing = {"nan_is_missing": True}
    return ((angles, Accepted(ANGLES.low, ANGLES.high, **missing)),
            (velocities, Accepted(VELOCITIES.low, VELOCITIES.high, **missing)))


def state_fields(joints: int) -> dict:
    """What the controller state's fields beside the filter's estimate and covariances (and
    the law, one of the laws) may hold on an arm of ``joints``: the filter's memory, its step
    count, the last torque, the H∞ states, the held residuals and the settings init checked."""
    return {"stats": MEMORY, "k": COUNT, "tau": TORQUES, "xc": MEMORY,
            "v_ftc": ACCELERATIONS, "held": LOSSES,
            "rejoin": ((joints, Accepted(-2 * ANGLE_LIMIT, 2 * ANGLE_LIMIT)),
                       (joints, Accepted(-2 * VELOCITY_LIMIT, 2 * VELOCITY_LIMIT)),
                       (joints, Accepted(0.0, 1e6))),
            "threshold": THRESHOLD, "warmup": WARMUP,
            "start": ((1, INITIAL_COVARIANCE), (1, INITIAL_PROCESS_NOISE),
                      (1, INITIAL_MEASUREMENT_NOISE)),
            "gate_count": COUNT}


def arm_state(joints: int) -> tuple[tuple[int, Accepted], ...]:
    """What the arm's state [θ; ω] (or an estimate of it) may hold."""
    return ((joints, ANGLES), (joints, VELOCITIES))


def filter_state(n: int, joints: int) -> dict[str, tuple[tuple[int, Accepted], ...]]:
    """What a filter's estimate and covariances may hold (n states, ``joints`` joints)."""
    x = arm_state(joints)
    return {"x_hat": x + (((n - 2 * joints, LOSSES),) if n > 2 * joints else ()),
            "P": ((n * n, covariance(n)),), "Q_hat": ((n * n, covariance(n)),),
            "R_hat": ((4 * joints * joints, covariance(2 * joints)),)}
