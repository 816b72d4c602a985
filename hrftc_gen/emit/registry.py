"""The one list of everything that is emitted as C.

`generate`, `verify` and the tests all loop over :func:`registry`; adding a Function to the
generated code is one :class:`Emitted` entry here, nothing else. Each entry says which C
source it goes to, what it is (for the header's comments), from what range `verify`
draws each of its inputs, and what values the C accepts for each
(:mod:`hrftc_gen.symbolic.contract`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache

import casadi as ca
import numpy as np

from ..symbolic import contract as accepted
from ..symbolic.config import GeneratorConfig
from ..symbolic.contract import Accepted
from ..symbolic.control import LAWS, ControlLaws
from ..symbolic.controller import ControllerStep, controller_trajectory
from ..symbolic.estimation import VARIANTS, FilterStep, filter_step, filter_trajectory


@dataclass(frozen=True)
class Box:
    """Inputs drawn uniformly, element by element, from [low, high]."""

    low: tuple[float, ...]
    high: tuple[float, ...]

    def sample(self, rng: np.random.Generator, count: int) -> np.ndarray:
        return rng.uniform(self.low, self.high, size=(count, len(self.low)))


def per_joint(joints: int, low: float, high: float) -> Box:
    """The same range for each of ``joints``."""
    return Box((low,) * joints, (high,) * joints)


@lru_cache(maxsize=None)
def signal_domains(joints: int) -> dict[str, Box]:
    """Realistic ranges of the named signals of an arm of ``joints`` (issue 2): every input
    called so is drawn from these."""
    angles, velocities = per_joint(joints, -np.pi, np.pi), per_joint(joints, -5.0, 5.0)
    return {
        "theta": angles,  # rad
        "omega": velocities,  # rad/s
        "x": Box(angles.low + velocities.low, angles.high + velocities.high),
        "tau": per_joint(joints, -20.0, 20.0),
        "rho": per_joint(joints, 0.0, 0.95),
        "alpha": per_joint(joints, -20.0, 20.0),  # rad/s²
    }


@dataclass(frozen=True)
class Choice:
    """Inputs drawn from a few allowed values (a mode switch, a flag)."""

    values: tuple[float, ...]

    def sample(self, rng: np.random.Generator, count: int) -> np.ndarray:
        return rng.choice(np.asarray(self.values, dtype=float), size=(count, 1))


@dataclass(frozen=True)
class Flags:
    """n flags of 0 or 1, each 1 with a probability drawn per sample (a mask: mostly ones in
    some samples, mostly zeros in others)."""

    n: int

    def sample(self, rng: np.random.Generator, count: int) -> np.ndarray:
        return (rng.uniform(size=(count, self.n)) < rng.uniform(size=(count, 1))).astype(float)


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
class Stacked:
    """A flat vector made of parts, each drawn from its own domain (a controller's state)."""

    parts: tuple

    def sample(self, rng: np.random.Generator, count: int) -> np.ndarray:
        return np.hstack([part.sample(rng, count) for part in self.parts])


#: What the C accepts for each named signal (bad input never corrupts); an input
#: made of parts is a tuple of (size, Accepted) segments.
Contract = tuple[tuple[int, Accepted], ...]
ERROR_LIMIT = 2 * accepted.ANGLE_LIMIT  # a difference of two angles (or velocities)


@lru_cache(maxsize=None)
def signal_contracts(joints: int) -> dict[str, Accepted | Contract]:
    """What the C accepts for each named signal of an arm of ``joints``."""
    x = accepted.arm_state(joints)
    return {
        "theta": accepted.ANGLES, "theta_ref": accepted.ANGLES,
        "omega": accepted.VELOCITIES, "omega_ref": accepted.VELOCITIES,
        "x": x, "x_hat0": x, "y": accepted.measurements(joints, joints),
        "rho": accepted.LOSSES, "residual": accepted.LOSSES,
        "alpha": accepted.ACCELERATIONS, "alpha_ref": accepted.ACCELERATIONS,
        "v": accepted.ACCELERATIONS,
        "e": Accepted(-ERROR_LIMIT, ERROR_LIMIT), "edot": Accepted(-ERROR_LIMIT, ERROR_LIMIT),
        "armed": accepted.FLAG, "usable": accepted.MASK,
        "P0": accepted.INITIAL_COVARIANCE, "Q0": accepted.INITIAL_PROCESS_NOISE,
        "R0": accepted.INITIAL_MEASUREMENT_NOISE,
        **accepted.state_fields(joints),  # the controller's state fields, as inputs of the other steps
        "law": accepted.law_choice(len(LAWS)),
    }


@dataclass(frozen=True)
class Emitted:
    """One Function emitted as C: ``hrftc_<name>`` in ``hrftc_<group>`` sources."""

    function: ca.Function
    group: str
    summary: str  # one line of ASCII for the C header
    joints: int  # the arm's (the named signals' sizes)
    domains: dict[str, Box | Choice | Covariance | Stacked] = field(default_factory=dict)
    #: The Function's inputs along verify's reference run (its signals x, tau, rho, y, ...),
    #: when they are not those signals themselves (a filter's are its own states).
    along: Callable[[dict], dict] | None = field(default=None, compare=False)
    #: Set on a controller step: its state layout gives the C struct API (hrftc_step & co).
    controller: ControllerStep | None = field(default=None, compare=False)
    #: Set on a filter step: what its memory's parts are (verify's single-precision scales).
    filter: FilterStep | None = field(default=None, compare=False)
    #: What the C accepts for inputs whose name alone does not say (see signal_contracts).
    accepts: dict[str, Accepted | Contract] = field(default_factory=dict, compare=False)

    @property
    def name(self) -> str:
        return self.function.name()

    def domain(self, input_name: str) -> Box | Choice | Covariance | Stacked:
        try:
            return self.domains.get(input_name) or signal_domains(self.joints)[input_name]
        except KeyError:
            raise KeyError(f"{self.name}: no sampling range for input '{input_name}'") from None

    def contract(self, input_name: str) -> Contract:
        """What the C accepts for ``input_name``: (size, Accepted) segments covering it."""
        f = self.function
        size = f.numel_in(f.name_in().index(input_name))
        return signal_contract(input_name, size, self.joints, self.accepts.get(input_name),
                               self.name)


def signal_contract(name: str, size: int, joints: int, spec: Accepted | Contract | None = None,
                    where: str = "") -> Contract:
    """``spec`` (or the named signal's contract on an arm of ``joints``) as segments covering
    ``size`` values."""
    spec = spec or signal_contracts(joints).get(name)
    if spec is None:
        raise KeyError(f"{where}: no accepted range for input '{name}'")
    segments = ((size, spec),) if isinstance(spec, Accepted) else spec
    assert sum(n for n, _ in segments) == size, (where, name)
    return segments


def _remembered(compute: Callable[[dict], dict]) -> Callable[[dict], dict]:
    """``compute`` evaluated once per run dict (the controller's run feeds two entries)."""
    last: dict = {}

    def along(run: dict) -> dict:
        if last.get("run") is not run:
            last.update(run=run, value=compute(run))
        return last["value"]
    return along


def registry(config: GeneratorConfig) -> tuple[Emitted, ...]:
    """Every emitted Function for ``config``, in emission order."""
    arm = config.plant()
    filters = {variant: filter_step(arm, variant, config.filter) for variant in VARIANTS}
    laws = ControlLaws(arm, config.control)
    # The A465's model is eq. (43); another arm's comes from its URDF.
    source = "eq. (43)" if config.robot is None else "from the URDF"
    friction = "" if config.robot is None else " + friction"
    model = (
        (arm.mass_matrix, f"mass matrix D(theta), {source}"),
        (arm.coriolis_matrix, "Coriolis and viscous matrix C(theta, omega), eq. (43)"
         if config.robot is None else "Coriolis matrix C(theta, omega) of D's Christoffel symbols"),
        (arm.bias, f"bias torque C(theta, omega) omega + g(theta){friction}, {source}"),
        (arm.dynamics, "continuous dynamics xdot = f(x, tau, rho), eqs. (42), (21)"),
        (arm.plant_step, "one RK4 sample of Te: x(k+1) from x(k), tau and rho held"),
        (arm.dynamics_jac_x, "Jacobian df/dx of the continuous dynamics"),
        (arm.dynamics_jac_tau, "Jacobian df/dtau of the continuous dynamics"),
        (arm.dynamics_jac_rho, "Jacobian df/drho of the continuous dynamics"),
        (arm.inverse_dynamics,
         f"inverse dynamics tau = D(theta) alpha + C(theta, omega) omega + g(theta){friction}"))
    return tuple(Emitted(f, "model", summary, arm.n) for f, summary in model) + tuple(
        _filter_entry(step) for step in filters.values()) + _law_entries(laws) + tuple(
        entry for variant, name in CONTROLLER_STEPS.items()
        for entry in _controller_entries(ControllerStep(filters[variant], laws, name)))


#: The closed-loop steps emitted: filter variant -> name of the flat step Function.
CONTROLLER_STEPS = {"ajukf": "controller_step", "jukf": "controller_step_jukf"}

THRESHOLDS = Box((0.005,), (0.1,))


def estimated_losses(joints: int) -> Box:
    """Losses a little outside [0, 1): the laws must clip what a filter hands them."""
    return per_joint(joints, -0.1, 1.0)


def _filter_domains(step) -> dict:
    n, nj, arm = step.n, step.nj, signal_domains(step.nj)["x"]
    losses = estimated_losses(nj)
    angles_losses = arm.low + losses.low[:n - 2 * nj]
    highs = arm.high + losses.high[:n - 2 * nj]
    return {"x_hat": Box(angles_losses, highs), "P": Covariance(n, 0.1),
            "Q_hat": Covariance(n, 3e-3), "R_hat": Covariance(step.nx, 3e-3),
            "stats": Box((-1e-4,) * step.n_stats, (1e-4,) * step.n_stats),
            "k": Box((0.0,), (5000.0,)),
            "y": arm}


def _filter_contracts(step) -> dict[str, Contract]:
    return accepted.filter_state(step.n, step.nj)


def _filter_entry(step) -> Emitted:
    variant = step.name.removesuffix("_step")
    return Emitted(
        step.function, "controller",
        f"one {variant.upper()} step (docs/estimation.md): estimate at k from k-1, tau(k-1), y(k)",
        step.nj, _filter_domains(step), along=lambda run: filter_trajectory(step, run["tau"], run["y"]),
        accepts=_filter_contracts(step), filter=step)


def _law_entries(laws: ControlLaws) -> tuple[Emitted, ...]:
    order, nj = laws.hinf.order, laws.nj
    domains, losses = signal_domains(nj), estimated_losses(nj)
    errors = {"e": per_joint(nj, -0.5, 0.5), "edot": per_joint(nj, -3.0, 3.0),  # rad, rad/s
              "alpha_ref": domains["alpha"]}
    return (
        Emitted(laws.feedback_linearisation, "controller",
                "feedback linearisation with loss compensation, tau = (D v + C omega + g)/(1 - rho)",
                nj, {"v": domains["alpha"], "rho": losses}),
        Emitted(laws.hinf_law, "controller",
                "one sample of the per-joint discrete H-infinity controller (eqs. 27-32)",
                nj, {"xc": per_joint(order * nj, -1.0, 1.0), **errors}),
        Emitted(laws.ntsm_law, "controller",
                "acceleration asked by the non-singular terminal sliding mode law (eqs. 34, 40)",
                nj, errors),
        Emitted(laws.smc_law, "controller",
                "acceleration asked by the linear sliding mode law (the SM-FTC comparator)",
                nj, errors),
        Emitted(laws.fuzzy_switch, "controller",
                "fuzzy switch: held residuals, memberships of 'normal', phi1 (eqs. 25, 26)",
                nj, {"residual": losses, "held": per_joint(nj, 0.0, 1.0),
                 "armed": Choice((0.0, 1.0)), "threshold": THRESHOLDS}),
    )


def _controller_entries(step: ControllerStep) -> tuple[Emitted, ...]:
    filter_domains = _filter_domains(step.filter)
    order, nj = step.laws.hinf.order, step.nj
    domains = signal_domains(nj)
    parts = {"tau": domains["tau"],
             "xc": per_joint(order * nj, -1.0, 1.0),
             "v_ftc": domains["alpha"],
             "held": per_joint(nj, 0.0, 0.5), "threshold": THRESHOLDS,
             "warmup": Box((0.0,), (3.0,)), "law": Choice(tuple(range(len(LAWS)))),
             "start": Box((1e-3, 1e-10, 1e-10), (10.0, 1e-4, 1e-2)),
             "rejoin": Box((-2.0,) * nj + (-5.0,) * nj + (0.0,) * nj,
                           (2.0,) * nj + (5.0,) * nj + (1.0,) * nj),
             "gate_count": per_joint(2 * nj, 0.0, 1e4)}
    state = Stacked(tuple(filter_domains.get(f.name) or parts[f.name] for f in step.layout))
    state_contract = {"state": step.state_contract}
    trajectory = _remembered(lambda run: controller_trajectory(step, run))
    references = {"theta_ref": domains["theta"], "omega_ref": domains["omega"],
                  "alpha_ref": domains["alpha"]}
    init = Emitted(step.init, "controller",
                   f"the state of {step.name} at start: filter at [x_hat0; 0], P0 I, Q0 I, R0 I",
                   nj, {"x_hat0": domains["x"], "P0": Box((1e-3,), (10.0,)),
                    "Q0": Box((1e-10,), (1e-4,)), "R0": Box((1e-10,), (1e-2,)),
                    "threshold": THRESHOLDS, "warmup": Box((0.0,), (3.0,)),
                    "law": Choice(tuple(range(len(LAWS))))})
    variant = step.filter.name.removesuffix("_step").upper()
    run = Emitted(step.function, "controller",
                  f"the whole controller for one sample ({variant}, detector, switch, laws)",
                  nj, {"state": state, "y": filter_domains["y"], **references},
                  along=trajectory, controller=step,
                  accepts=state_contract)
    hold = Emitted(step.hold, "controller",
                   f"the safe torque hrftc_step{step.name.removeprefix('controller_step')} holds"
                   " on a rejected call: gravity compensation of the diagnosed arm",
                   nj, {"state": state}, along=trajectory,
                   accepts=state_contract)
    # The recovery is handed a state with 0 wherever its mask says unusable; drawn from the
    # same states, masked at random (along the run: every entry usable).
    recover = Emitted(step.recover, "controller",
                      f"a state hrftc_step{step.name.removeprefix('controller_step')} cannot use,"
                      " re-initialised from the measurement (HRFTC_RECOVERED)",
                      nj, {"state": state, "usable": Flags(step.size), "y": filter_domains["y"],
                       **references},
                      along=lambda run: _recovering(trajectory(run)),
                      accepts={"state": ((step.size, accepted.Accepted(-accepted.COUNT_LIMIT,
                                                                       accepted.COUNT_LIMIT)),)})
    return init, run, hold, recover


def _recovering(trajectory: dict) -> dict:
    """The recovery's inputs along the controller's run: its states, every entry usable."""
    return {**trajectory, "usable": np.ones_like(trajectory["state"])}
