"""The one list of everything that is emitted as C.

`generate`, `verify` and the tests all loop over :func:`registry`; adding a Function to the
generated code is one :class:`Emitted` entry here, nothing else. Each entry says which C
source it goes to, what it is (for the header's comments) and from what range `verify`
draws each of its inputs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from .config import GeneratorConfig
from .estimation import VARIANTS, filter_step, filter_trajectory
from .model import N_JOINTS


@dataclass(frozen=True)
class Box:
    """Inputs drawn uniformly, element by element, from [low, high]."""

    low: tuple[float, ...]
    high: tuple[float, ...]

    def sample(self, rng: np.random.Generator, count: int) -> np.ndarray:
        return rng.uniform(self.low, self.high, size=(count, len(self.low)))


ANGLES = Box((-np.pi,) * N_JOINTS, (np.pi,) * N_JOINTS)  # rad
VELOCITIES = Box((-5.0,) * N_JOINTS, (5.0,) * N_JOINTS)  # rad/s
#: Realistic ranges of the named signals (issue 2): every input called so is drawn from these.
SIGNAL_DOMAINS: dict[str, Box] = {
    "theta": ANGLES,
    "omega": VELOCITIES,
    "x": Box(ANGLES.low + VELOCITIES.low, ANGLES.high + VELOCITIES.high),
    "tau": Box((-20.0,) * N_JOINTS, (20.0,) * N_JOINTS),
    "rho": Box((0.0,) * N_JOINTS, (0.95,) * N_JOINTS),
    "alpha": Box((-20.0,) * N_JOINTS, (20.0,) * N_JOINTS),  # rad/s²
}


@dataclass(frozen=True)
class Covariance:
    """Symmetric positive definite n×n inputs, column-major: A Aᵀ + εI with A's entries of size
    ``scale`` (what a filter meets: every covariance it is handed is one)."""

    n: int
    scale: float = 1.0
    epsilon: float = 1e-6

    def sample(self, rng: np.random.Generator, count: int) -> np.ndarray:
        A = rng.normal(0.0, self.scale, size=(count, self.n, self.n)) / np.sqrt(self.n)
        M = A @ A.transpose(0, 2, 1) + self.epsilon * self.scale ** 2 * np.eye(self.n)
        return M.transpose(0, 2, 1).reshape(count, -1)


@dataclass(frozen=True)
class Emitted:
    """One Function emitted as C: ``hrftc_<name>`` in ``hrftc_<group>`` sources."""

    function: ca.Function
    group: str
    summary: str  # one line of ASCII for the C header
    domains: dict[str, Box | Covariance] = field(default_factory=dict)
    #: The Function's inputs along verify's reference run (its signals x, tau, rho, y, ...),
    #: when they are not those signals themselves (a filter's are its own states).
    along: Callable[[dict], dict] | None = field(default=None, compare=False)

    @property
    def name(self) -> str:
        return self.function.name()

    def domain(self, input_name: str) -> Box | Covariance:
        try:
            return self.domains.get(input_name) or SIGNAL_DOMAINS[input_name]
        except KeyError:
            raise KeyError(f"{self.name}: no sampling range for input '{input_name}'") from None


def registry(config: GeneratorConfig) -> tuple[Emitted, ...]:
    """Every emitted Function for ``config``, in emission order."""
    arm = config.plant()
    return (
        Emitted(arm.mass_matrix, "model", "mass matrix D(theta), eq. (43)"),
        Emitted(arm.coriolis_matrix, "model", "Coriolis and viscous matrix C(theta, omega), eq. (43)"),
        Emitted(arm.bias, "model", "bias torque C(theta, omega) omega + g(theta), eq. (43)"),
        Emitted(arm.dynamics, "model", "continuous dynamics xdot = f(x, tau, rho), eqs. (42), (21)"),
        Emitted(arm.plant_step, "model", "one RK4 sample of Te: x(k+1) from x(k), tau and rho held"),
        Emitted(arm.dynamics_jac_x, "model", "Jacobian df/dx of the continuous dynamics"),
        Emitted(arm.dynamics_jac_tau, "model", "Jacobian df/dtau of the continuous dynamics"),
        Emitted(arm.dynamics_jac_rho, "model", "Jacobian df/drho of the continuous dynamics"),
        Emitted(arm.inverse_dynamics, "model",
                "inverse dynamics tau = D(theta) alpha + C(theta, omega) omega + g(theta)"),
    ) + tuple(_filter_entry(config, variant) for variant in VARIANTS)


def _filter_entry(config: GeneratorConfig, variant: str) -> Emitted:
    step = filter_step(config.plant(), variant, config.filter)
    n = step.n
    angles_losses = ANGLES.low + VELOCITIES.low + ((-0.1,) * N_JOINTS if n > 6 else ())
    highs = ANGLES.high + VELOCITIES.high + ((1.0,) * N_JOINTS if n > 6 else ())
    return Emitted(
        step.function, "estimation",
        f"one {variant.upper()} step (MODEL.md section 2): estimate at k from k-1, tau(k-1), y(k)",
        {"x_hat": Box(angles_losses, highs), "P": Covariance(n, 0.1),
         "Q_hat": Covariance(n, 3e-3), "R_hat": Covariance(6, 3e-3),
         "stats": Box((-1e-4,) * step.n_stats, (1e-4,) * step.n_stats),
         "k": Box((0.0,), (5000.0,)),
         "y": Box(ANGLES.low + VELOCITIES.low, ANGLES.high + VELOCITIES.high)},
        along=lambda run: filter_trajectory(step, run["tau"], run["y"]))
