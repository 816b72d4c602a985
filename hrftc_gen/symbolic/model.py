"""The Thermo CRS A465 arm, first three joints, as CasADi expressions and Functions.

This is the one place where the plant lives (docs/model.md): the identified parameters of
Table 1 and the expressions of D(θ), C(θ, ω) and g(θ) of eq. (43), with the actuator fault
of eq. (21) entering as (I − ρ)τ. Everything downstream (estimators, controllers, the
generated C) is derived from the Functions built here, so a user with another reading of
eq. (43), or another arm, changes this module only.

State ``x = [θ1, θ2, θ3, ω1, ω2, ω3]`` (rad, rad/s), input ``τ`` (the identified model's
torque units), loss ``ρ = [ρ1, ρ2, ρ3]`` with ρj ∈ [0, 1] (0 healthy, 1 dead).

    >>> from hrftc_gen.symbolic.model import A465
    >>> arm = A465()
    >>> x_next = arm.plant_step(x, tau, rho)     # one RK4 step of Te seconds
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import cached_property

import casadi as ca

N_JOINTS = 3
N_STATES = 2 * N_JOINTS
#: Explicit Runge-Kutta schemes by name: the rows of the Butcher matrix (one per stage), the
#: weights' numerators and their common denominator (so RK4 is spelled as it is printed).
INTEGRATORS: dict[str, tuple[tuple[tuple[float, ...], ...], tuple[float, ...], float]] = {
    "euler": (((),), (1.0,), 1.0),
    "heun": (((), (1.0,)), (1.0, 1.0), 2.0),
    "rk4": (((), (0.5,), (0.0, 0.5), (0.0, 0.0, 1.0)), (1.0, 2.0, 2.0, 1.0), 6.0),
}


@dataclass(frozen=True)
class A465Parameters:
    """Identified parameters b1..b17 of eq. (43), Table 1 of the paper (non-SI, as identified)."""

    b1: float = 0.4701
    b2: float = 0.1094
    b3: float = 0.0151
    b4: float = 0.0591
    b5: float = 0.0626
    b6: float = 0.0229
    b7: float = -0.0054
    b8: float = -0.0051
    b9: float = 0.0097
    b10: float = 0.7741
    b11: float = 0.2345
    b12: float = 0.0731
    b13: float = 0.1991
    b14: float = 0.0603
    b15: float = 0.7218
    b16: float = 0.1033
    b17: float = 0.0906

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(field.name for field in dataclasses.fields(cls))

    def as_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class Discretisation:
    """Fixed-step RK4 at the sample period ``Te`` (s), split into ``substeps`` RK4 steps."""

    Te: float = 1e-3
    substeps: int = 1


def mass_matrix_expr(p: A465Parameters, theta: ca.SX) -> ca.SX:
    """D(θ) of eq. (43) in the reading of docs/method.md (identified row by row, not
    symmetric)."""
    s2, s3 = ca.sin(theta[1]), ca.sin(theta[2])
    c2, c3 = ca.cos(theta[1]), ca.cos(theta[2])
    c23 = c2 * c3 + s2 * s3  # cos(θ2 − θ3)
    d11 = (p.b1 + p.b5 + p.b2 * s2**2 + p.b6 * c2**2 + p.b4 * s3**2 + p.b7 * c3**2
           + 2 * p.b3 * s2 * s3)
    zero = ca.SX(0)
    return ca.blockcat([
        [d11, zero, zero],
        [zero, p.b13 + 0.5 * p.b3 * c23, p.b14 + 0.5 * p.b3 * c23],
        [zero, p.b17 + 0.5 * p.b3 * c23, ca.SX(p.b16)],
    ])


def _least_on_square(constant: float, aa: float, bb: float, ab: float) -> float:
    """The least of q(a, b) = constant + aa·a² + bb·b² + 2·ab·a·b over the square [−1, 1]²,
    exactly: a quadratic's minimum over a box lies at a critical point of its restriction to
    the interior, an edge or a corner, and these are few and known."""
    def on_edge(fixed_sq: float, fixed_lin: float, curvature: float) -> list[float]:
        # q along an edge: constant + fixed_sq + curvature·u² + 2·fixed_lin·u, u in [−1, 1]
        points = [-1.0, 1.0]
        if curvature > 0 and abs(fixed_lin / curvature) <= 1:
            points.append(-fixed_lin / curvature)
        return [constant + fixed_sq + curvature * u * u + 2 * fixed_lin * u for u in points]

    values = [constant]  # the centre: the interior's one critical point (or on its line)
    for side in (-1.0, 1.0):
        values += on_edge(aa, ab * side, bb)  # a = side
        values += on_edge(bb, ab * side, aa)  # b = side
    return min(values)


def mass_matrix_least_pivots(p: A465Parameters) -> tuple[float, float]:
    """The least values over every θ of D(θ)'s two independent blocks (eq. 43): D11 and the
    determinant of the lower 2×2 block, exactly, from the form of :func:`mass_matrix_expr`
    (no grid). D11 = b1 + b5 + b6 + b7 + (b2 − b6) s2² + (b4 − b7) s3² + 2 b3 s2 s3 with
    s2 = sin θ2 and s3 = sin θ3 free in [−1, 1]² (θ2 and θ3 are independent); the block's
    entries move together with m = b3/2 · cos(θ2 − θ3), which takes every value in
    [−|b3|/2, |b3|/2], and its determinant (b13 + m) b16 − (b14 + m)(b17 + m) is concave in m,
    so its least value is at one end. D is invertible for every θ iff both stay away from 0
    (they start positive at the paper's parameters, and are continuous)."""
    least_d11 = _least_on_square(p.b1 + p.b5 + p.b6 + p.b7, p.b2 - p.b6, p.b4 - p.b7, p.b3)
    ends = (-0.5 * abs(p.b3), 0.5 * abs(p.b3))
    least_block = min((p.b13 + m) * p.b16 - (p.b14 + m) * (p.b17 + m) for m in ends)
    return least_d11, least_block


def coriolis_matrix_expr(p: A465Parameters, theta: ca.SX, omega: ca.SX) -> ca.SX:
    """C(θ, ω) of eq. (43), viscous terms b10, b15 included (docs/model.md)."""
    s2, s3 = ca.sin(theta[1]), ca.sin(theta[2])
    c2, c3 = ca.cos(theta[1]), ca.cos(theta[2])
    s23 = s2 * c3 - c2 * s3  # sin(θ2 − θ3)
    S23 = s2 * c3 + c2 * s3  # sin(θ2 + θ3)
    w1, w2, w3 = omega[0], omega[1], omega[2]
    return ca.blockcat([
        [ca.SX(0), (p.b2 * s2 * c2 + p.b3 * c2 * s3) * w1, (p.b3 * s2 * c3 + p.b4 * s3 * c3) * w1],
        [-(2 * p.b11 * s2 * c2 + 2 * p.b12 * s3 * c3 + 0.5 * p.b3 * S23) * w1,
         -0.5 * p.b3 * s23 * w2 + p.b10, 0.5 * p.b3 * s23 * w3],
        [-(2 * p.b12 * s3 * c3 + 0.5 * p.b3 * s2 * c3) * w1, -0.5 * p.b3 * s23 * w2, ca.SX(p.b15)],
    ])


def gravity_expr(p: A465Parameters, theta: ca.SX) -> ca.SX:
    """g(θ) of eq. (43); joint 1 turns about the vertical and feels no gravity."""
    s2, s3 = ca.sin(theta[1]), ca.sin(theta[2])
    return ca.vertcat(0, p.b8 * s2 + p.b9 * s3, p.b9 * s3)


def runge_kutta_step(derivative, x, h: float, integrator: str, zero):
    """One step of length h of ``integrator``'s explicit Runge-Kutta scheme (:data:`INTEGRATORS`)
    for ẋ = derivative(x); ``zero`` is x's zero (an SX or an array: the sums start there)."""
    a, b, denominator = INTEGRATORS[integrator]
    stages = []
    for row in a:
        shift = sum((h * coefficient * k for coefficient, k in zip(row, stages) if coefficient),
                    zero)
        stages.append(derivative(x + shift))
    return x + (h / denominator) * sum((weight * k for weight, k in zip(b, stages)), zero)


def _function(name: str, inputs: dict[str, ca.SX], outputs: dict[str, ca.SX]) -> ca.Function:
    # Dense outputs: the C API then hands out plain column-major arrays of fixed size.
    return ca.Function(name, list(inputs.values()), [ca.densify(v) for v in outputs.values()],
                       list(inputs), list(outputs))


class SerialArm:
    """A serial arm of ``n`` actuated joints with actuator loss, as CasADi Functions.

    A subclass gives the rigid-body model's expressions: :meth:`mass_matrix_expr` D(θ),
    :meth:`coriolis_matrix_expr` C(θ, ω), :meth:`velocity_torque_expr` C(θ, ω) ω (a subclass
    may have a cheaper form of it), :meth:`gravity_expr` g(θ) and, where the arm has joint
    friction outside C, :meth:`friction_expr`. Every Function (the dynamics with the fault of
    eq. (21), the sample step, the inverse dynamics and the Jacobians) is derived here from
    them, the same for every arm.

    Every Function takes and returns dense column vectors/matrices (column-major in C).
    Functions are built on first use and cached; nothing is computed at construction.
    """

    #: The arm's name in the generated files and the manifest.
    name = "arm"
    #: How the loss-jump test propagates its signature when the filter's options leave it to
    #: the arm (FilterOptions.signature_scheme "auto"): by the sigma points, which skips
    #: differentiating the dynamics (an AJUKF step of 105,477 symbolic instructions instead
    #: of 122,591 on the packaged 6-joint arm, 46,288 instead of 54,444 on a 4-joint one).
    signature_scheme = "sigma"
    #: How the filter keeps its loss estimates within their bounds when the options leave it
    #: to the arm (FilterOptions.loss_bounds "auto"): by projecting the whole estimate.
    loss_bounds = "project"

    def __init__(self, n: int, discretisation: Discretisation | None = None):
        self.n = n
        self.discretisation = discretisation if discretisation is not None else Discretisation()
        self._x = ca.SX.sym("x", 2 * n)
        self._tau = ca.SX.sym("tau", n)
        self._rho = ca.SX.sym("rho", n)

    @property
    def n_states(self) -> int:
        return 2 * self.n

    @property
    def joint_kinds(self) -> tuple[str, ...]:
        """"revolute" or "prismatic", per joint."""
        return ("revolute",) * self.n

    @property
    def Te(self) -> float:
        return self.discretisation.Te

    # -- the rigid-body model: a subclass's ----------------------------------------------------
    def mass_matrix_expr(self, theta: ca.SX) -> ca.SX:
        raise NotImplementedError

    def coriolis_matrix_expr(self, theta: ca.SX, omega: ca.SX) -> ca.SX:
        raise NotImplementedError

    def gravity_expr(self, theta: ca.SX) -> ca.SX:
        raise NotImplementedError

    def velocity_torque_expr(self, theta: ca.SX, omega: ca.SX) -> ca.SX:
        """C(θ, ω) ω."""
        return self.coriolis_matrix_expr(theta, omega) @ omega

    def friction_expr(self, omega: ca.SX) -> ca.SX | None:
        """Joint friction outside C(θ, ω) ω, or None (the A465's viscous terms are in C)."""
        return None

    def bias_expr(self, theta: ca.SX, omega: ca.SX) -> ca.SX:
        """C(θ, ω) ω + g(θ) (+ friction): the torque the arm needs at rest acceleration."""
        h = self.velocity_torque_expr(theta, omega) + self.gravity_expr(theta)
        friction = self.friction_expr(omega)
        return h if friction is None else h + friction

    # -- the three matrices ---------------------------------------------------------------------
    @cached_property
    def mass_matrix(self) -> ca.Function:
        """theta[n] -> D[n x n]."""
        theta = ca.SX.sym("theta", self.n)
        return _function("mass_matrix", {"theta": theta}, {"D": self.mass_matrix_expr(theta)})

    @cached_property
    def coriolis_matrix(self) -> ca.Function:
        """(theta[n], omega[n]) -> C[n x n]."""
        theta, omega = ca.SX.sym("theta", self.n), ca.SX.sym("omega", self.n)
        return _function("coriolis_matrix", {"theta": theta, "omega": omega},
                         {"C": self.coriolis_matrix_expr(theta, omega)})

    @cached_property
    def bias(self) -> ca.Function:
        """(theta[n], omega[n]) -> h[n] = C(θ, ω) ω + g(θ), the torque the arm needs at rest acceleration."""
        theta, omega = ca.SX.sym("theta", self.n), ca.SX.sym("omega", self.n)
        return _function("bias", {"theta": theta, "omega": omega},
                         {"h": self.bias_expr(theta, omega)})

    @cached_property
    def inverse_dynamics(self) -> ca.Function:
        """(theta[n], omega[n], alpha[n]) -> tau[n] = D(θ) α + C(θ, ω) ω + g(θ), healthy arm.

        The torque that gives the acceleration α; the feedback linearisation of §3.4 and the
        feed-forward of a reference trajectory."""
        theta, omega = ca.SX.sym("theta", self.n), ca.SX.sym("omega", self.n)
        alpha = ca.SX.sym("alpha", self.n)
        return _function("inverse_dynamics", {"theta": theta, "omega": omega, "alpha": alpha},
                         {"tau": self.inverse_dynamics_expr(theta, omega, alpha)})

    def inverse_dynamics_expr(self, theta: ca.SX, omega: ca.SX, alpha: ca.SX) -> ca.SX:
        """D(θ) α + C(θ, ω) ω + g(θ) (+ friction)."""
        tau = (self.mass_matrix_expr(theta) @ alpha + self.velocity_torque_expr(theta, omega)
               + self.gravity_expr(theta))
        friction = self.friction_expr(omega)
        return tau if friction is None else tau + friction

    @cached_property
    def configuration_joints(self) -> tuple[int, ...]:
        """The joints whose angles D, C and g depend on (the A465: θ2, θ3, joint 1 turning
        about the vertical), 0-based."""
        theta, omega = ca.SX.sym("theta", self.n), ca.SX.sym("omega", self.n)
        terms = ca.vertcat(ca.vec(self.mass_matrix_expr(theta)),
                           ca.vec(self.coriolis_matrix_expr(theta, omega)),
                           self.gravity_expr(theta))
        return tuple(i for i in range(self.n) if ca.depends_on(terms, theta[i]))

    # -- continuous and discrete dynamics -----------------------------------------------------
    def forcing_expr(self, theta: ca.SX, omega: ca.SX, tau: ca.SX, rho: ca.SX) -> ca.SX:
        """D(θ) ω̇ = (I − ρ) τ − C(θ, ω) ω − g(θ) (− friction), eqs. (42), (21)."""
        rhs = (1 - rho) * tau - self.velocity_torque_expr(theta, omega) - self.gravity_expr(theta)
        friction = self.friction_expr(omega)
        return rhs if friction is None else rhs - friction

    def acceleration_expr(self, theta: ca.SX, forcing: ca.SX) -> ca.SX:
        """ω̇ = D(θ)⁻¹ ``forcing``."""
        # A sparse symbolic solve: CasADi sees D's block structure (the A465: 1 + 2x2) and
        # exploits it.
        return ca.solve(self.mass_matrix_expr(theta), forcing)

    def dynamics_expr(self, x: ca.SX, tau: ca.SX, rho: ca.SX) -> ca.SX:
        """ẋ = f(x, τ, ρ): D(θ) ω̇ + C(θ, ω) ω + g(θ) = (I − ρ) τ, eqs. (42), (21)."""
        theta, omega = x[:self.n], x[self.n:]
        omega_dot = self.acceleration_expr(theta, self.forcing_expr(theta, omega, tau, rho))
        return ca.vertcat(omega, omega_dot)

    @cached_property
    def dynamics(self) -> ca.Function:
        """(x[2n], tau[n], rho[n]) -> xdot[2n]."""
        return _function("dynamics", {"x": self._x, "tau": self._tau, "rho": self._rho},
                         {"xdot": self.dynamics_expr(self._x, self._tau, self._rho)})

    def plant_step_expr(self, x: ca.SX, tau: ca.SX, rho: ca.SX, integrator: str = "rk4") -> ca.SX:
        """x(k+1) from x(k) over Te with τ, ρ held (zero-order hold), by ``integrator``'s
        explicit Runge-Kutta scheme (:data:`INTEGRATORS`) in ``substeps`` steps."""
        n, Te = self.discretisation.substeps, self.discretisation.Te
        for _ in range(n):
            x = runge_kutta_step(lambda z: self.dynamics_expr(z, tau, rho), x, Te / n, integrator,
                                 ca.SX.zeros(x.shape))
        return x

    @cached_property
    def plant_step(self) -> ca.Function:
        """(x[2n], tau[n], rho[n]) -> x_next[2n], one RK4 sample of Te seconds."""
        return _function("plant_step", {"x": self._x, "tau": self._tau, "rho": self._rho},
                         {"x_next": self.plant_step_expr(self._x, self._tau, self._rho)})

    # -- Jacobians of f, derived by CasADi ----------------------------------------------------
    def _dynamics_jacobian(self, name: str, wrt: ca.SX, out: str) -> ca.Function:
        f = self.dynamics_expr(self._x, self._tau, self._rho)
        return _function(name, {"x": self._x, "tau": self._tau, "rho": self._rho},
                         {out: ca.jacobian(f, wrt)})

    @cached_property
    def dynamics_jac_x(self) -> ca.Function:
        """(x, tau, rho) -> A[2n x 2n] = ∂f/∂x."""
        return self._dynamics_jacobian("dynamics_jac_x", self._x, "A")

    @cached_property
    def dynamics_jac_tau(self) -> ca.Function:
        """(x, tau, rho) -> B[2n x n] = ∂f/∂τ."""
        return self._dynamics_jacobian("dynamics_jac_tau", self._tau, "B")

    @cached_property
    def dynamics_jac_rho(self) -> ca.Function:
        """(x, tau, rho) -> F[2n x n] = ∂f/∂ρ."""
        return self._dynamics_jacobian("dynamics_jac_rho", self._rho, "F")

    def functions(self) -> tuple[ca.Function, ...]:
        """Every Function of the plant, in the order they are emitted."""
        return (self.mass_matrix, self.coriolis_matrix, self.bias, self.inverse_dynamics,
                self.dynamics, self.plant_step,
                self.dynamics_jac_x, self.dynamics_jac_tau, self.dynamics_jac_rho)


class A465(SerialArm):
    """The A465 plant (first three joints) with actuator loss: eq. (43) with Table 1's
    parameters (or a config's)."""

    name = "A465"
    #: Eq. (43) is 161 operations: its directional derivatives cost less than the fit through
    #: the sigma points (10,171 symbolic instructions per AJUKF step against 10,257).
    signature_scheme = "derivative"
    loss_bounds = "clip"

    def __init__(self, parameters: A465Parameters | None = None,
                 discretisation: Discretisation | None = None):
        super().__init__(N_JOINTS, discretisation)
        self.parameters = parameters if parameters is not None else A465Parameters()

    def mass_matrix_expr(self, theta: ca.SX) -> ca.SX:
        """D(θ), eq. (43)."""
        return mass_matrix_expr(self.parameters, theta)

    def coriolis_matrix_expr(self, theta: ca.SX, omega: ca.SX) -> ca.SX:
        """C(θ, ω), eq. (43), viscous terms b10, b15 included."""
        return coriolis_matrix_expr(self.parameters, theta, omega)

    def gravity_expr(self, theta: ca.SX) -> ca.SX:
        """g(θ), eq. (43)."""
        return gravity_expr(self.parameters, theta)
