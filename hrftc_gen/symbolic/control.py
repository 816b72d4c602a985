"""The control laws of the hybrid robust fault-tolerant controller (docs/control.md; paper §3).

Every law is a CasADi Function of the estimated state, the reference and its own state; the
assembly into one step per sample is :mod:`hrftc_gen.symbolic.controller`.

- **Feedback linearisation** (§3.4, step 4): ``τ = (I − ρ̃)⁻¹ (D(θ) v + C(θ, ω) ω + g(θ))``
  turns each joint into the double integrator ``θ̈ = v``; ρ̃ is the loss the law compensates
  (0 for the H∞ law, which is designed for the healthy arm). ρ̃ is clipped to
  [0, ``loss_bound``], so the compensation never amplifies a torque more than
  1 / (1 − loss_bound) (20× at the default 0.95) whatever ρ̂ the filter hands over.
- **H∞** (eqs. 27–32): one design for the double integrator of a joint: a bounded
  γ-iteration (bisection with SLICOT SB10FD, through slycot, python-control's backend) to the
  optimum γopt, then SB10FD's central controller at γ = ``gamma_margin`` · γopt, whose
  closed-loop ‖Tzw‖∞ is checked below γ with python-control, Tustin-discretised at Te. See
  :func:`design_hinf` for the generalised plant and its weights.
- **NTSMC** (eqs. 34, 35, 40) and the **SM-FTC** comparator: one builder,
  :meth:`ControlLaws.sliding_mode_law`, on the tracking error e = θ − θd:
  ``s = e + (1/β) ė^(p/q)`` (terminal) or ``s = ė + λ e`` (linear), the fractional power read
  as ``z^a := sign(z)|z|^a`` so it is defined at negative z, the sign function replaced by a
  saturation with boundary layer φ.
- **Fuzzy switch** (eqs. 25, 26): per actuator the membership of "residual is normal", φ1 its
  minimum over the actuators, φ2 = 1 − φ1. See :meth:`ControlLaws.fuzzy_switch` for why it
  cannot chatter.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings
from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np

from .contract import ACCELERATION_LIMIT, TORQUE_LIMIT
from ..errors import InputError
from .model import N_JOINTS, SerialArm

#: The laws a controller step can run, by their CLI names; the index is the C enum value.
LAWS = ("hrftc", "hinf", "ntsm-ftc", "smc-ftc")


@dataclass(frozen=True)
class ControlOptions:
    """Weights and gains of the laws (the generator config's ``[control]`` section)."""

    # H∞ weights (see design_hinf): performance W_p(s) = (s/M + ωb) / (s + ωb A) on e,
    # constant weights on the effort, the disturbance and the two measurement errors.
    hinf_bandwidth: float = 3.0          # ωb, rad/s: the tracking bandwidth asked for
    hinf_peak: float = 2.0               # M: allowed peak of the sensitivity
    hinf_steady_error: float = 0.01      # A: allowed low-frequency sensitivity
    hinf_effort: float = 0.1             # weight on the acceleration command v
    hinf_disturbance: float = 1.0        # rad/s²: size of the acceleration disturbance
    hinf_noise_position: float = 3e-3    # rad: error of the estimated angle (AJUKF's, measured)
    hinf_noise_velocity: float = 3e-2    # rad/s: error of the estimated velocity
    hinf_gamma_margin: float = 1.2       # γ = margin · γopt
    # NTSMC, eq. (34): s = e + (1/β) ė^(p/q), gain l + η, boundary layer φ.
    ntsm_p: int = 5
    ntsm_q: int = 3
    ntsm_beta: float = 10.0
    ntsm_gain: float = 40.0              # rad/s²
    ntsm_boundary: float = 0.05
    # SM-FTC: s = ė + λ e.
    smc_lambda: float = 20.0             # 1/s
    smc_gain: float = 40.0               # rad/s²
    smc_boundary: float = 0.5            # rad/s
    # s: time constant of the first-order low-pass on the sliding-mode laws' command v (0:
    # none): their boundary layer passes the estimate's sample-to-sample noise at a gain of
    # hundreds (docs/control.md measures 0.02 s).
    ftc_smoothing: float = 0.0
    loss_bound: float = 0.95             # largest ρ̂ compensated
    # per actuator, in the model's torque units: what it can deliver (every law saturates; the
    # default is the range the C accepts, which no run reaches; the A465's three here,
    # GeneratorConfig sizes it to its arm).
    tau_max: tuple[float, ...] = (TORQUE_LIMIT,) * N_JOINTS
    # Switch: membership falls from 1 at the threshold to 0 at (1 + band) · threshold.
    switch_band: float = 1.0
    switch_recovery_rate: float = 0.02   # 1/s: how fast a held residual may fall
    # Re-joining the reference after the estimate jumps (see ControlLaws.rejoin).
    rejoin_jump: float = 1.0             # rad, rad/s: a jump of the estimate in one sample
    rejoin_time: float = 0.8             # s: how long the laws take to lead the arm back


@dataclass(frozen=True)
class HinfDesign:
    """The per-joint H∞ controller and where it came from (written into the manifest)."""

    gamma_opt: float
    gamma: float
    closed_loop_norm: float
    phase_margin_deg: float
    crossover_rad_s: float
    gain_reduction_margin: float  # the loop stays stable for gains down to this factor
    continuous: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
    discrete: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
    Te: float

    @property
    def order(self) -> int:
        return self.discrete[0].shape[0]

    def provenance(self, options: ControlOptions) -> dict:
        Ad, Bd, Cd, Dd = self.discrete
        return {
            "method": "gamma-iteration by bisection with SLICOT SB10FD (slycot) to gamma_opt; "
                      "SB10FD central controller at gamma; closed-loop norm by python-control; "
                      "Tustin at Te",
            "weights": {name: value for name, value in dataclasses.asdict(options).items()
                        if name.startswith("hinf_")},
            "gamma_opt": self.gamma_opt, "gamma": self.gamma,
            "closed_loop_hinf_norm": self.closed_loop_norm,
            "phase_margin_deg": self.phase_margin_deg, "crossover_rad_s": self.crossover_rad_s,
            "gain_reduction_margin": self.gain_reduction_margin,
            "Te": self.Te, "discretisation": "tustin",
            "Ad": Ad.tolist(), "Bd": Bd.tolist(), "Cd": Cd.tolist(), "Dd": Dd.tolist(),
        }


def generalised_plant(o: ControlOptions):
    """The generalised plant of one joint, θ̈ = v + d after feedback linearisation.

    States [e, ė, xw] (xw: the performance weight's state), exogenous inputs
    w = [d, n_θ, n_ω] (acceleration disturbance standing for faults and model error, errors of
    the estimated angle and velocity), control u = v_fb, performance outputs
    z = [W_p e, w_u u], measurements y = [e + w_nθ n_θ, ė + w_nω n_ω].
    """
    import control

    wb, M, A = o.hinf_bandwidth, o.hinf_peak, o.hinf_steady_error
    a = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, -wb * A]])
    b1 = np.array([[0.0, 0.0, 0.0], [o.hinf_disturbance, 0.0, 0.0], [0.0, 0.0, 0.0]])
    b2 = np.array([[0.0], [1.0], [0.0]])
    c1 = np.array([[1.0 / M, 0.0, wb * (1.0 - A / M)], [0.0, 0.0, 0.0]])
    d12 = np.array([[0.0], [o.hinf_effort]])
    c2 = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    d21 = np.array([[0.0, o.hinf_noise_position, 0.0], [0.0, 0.0, o.hinf_noise_velocity]])
    return control.ss(a, np.hstack([b1, b2]), np.vstack([c1, c2]),
                      np.block([[np.zeros((2, 3)), d12], [d21, np.zeros((2, 1))]]))


GAMMA_CEILING = 1e8     # no controller below this γ: the weights are infeasible
GAMMA_TOLERANCE = 1e-4  # relative width at which the γ-iteration stops


def _suboptimal_controller(P, gamma: float):
    """SLICOT SB10FD's central controller for γ, or None when none exists at that γ."""
    import slycot

    try:
        return slycot.sb10fd(P.nstates, P.ninputs, P.noutputs, 1, 2, gamma, P.A, P.B, P.C, P.D)[:4]
    except slycot.exceptions.SlycotArithmeticError as error:
        if "gamma" in str(error).lower() or "riccati" in str(error).lower():
            return None  # not admissible at this γ: the iteration goes up
        raise


def optimal_gamma(P, where: str) -> float:
    """γ-iteration: bisection on γ with SB10FD's admissibility test, bounded in steps.

    (python-control's ``hinfsyn`` runs SB10AD's own iteration from γ = 1e100, which for some
    weights takes minutes; this loop is at most ~80 calls of a few milliseconds each.)"""
    import slycot

    try:
        high = 1.0
        while _suboptimal_controller(P, high) is None:
            high *= 10.0
            if high > GAMMA_CEILING:
                raise InputError(f"{where}: expected weights for which an H-infinity controller"
                                 f" exists, found none with gamma up to {GAMMA_CEILING:g}")
        low = 0.0
        while high - low > GAMMA_TOLERANCE * high:
            middle = 0.5 * (low + high)
            if _suboptimal_controller(P, middle) is None:
                low = middle
            else:
                high = middle
    except slycot.exceptions.SlycotError as error:
        message = " ".join(str(error).split())
        raise InputError(f"{where}: expected weights for which an H-infinity controller exists,"
                         f" SLICOT says: {message}") from None
    return high


@functools.lru_cache(maxsize=16)
def design_hinf(options: ControlOptions, Te: float, where: str = "config") -> HinfDesign:
    """Synthesise, check and discretise the per-joint H∞ controller (eqs. 27–32).

    Weights for which no controller exists, or whose controller fails the checks, are an
    :class:`InputError` naming ``where`` (the config file) and the ``[control]`` keys. Kept
    for the last few settings: reading a config checks the design and building the laws uses
    it, and a synthesis takes most of a tenth of a second."""
    import control

    P = generalised_plant(options)
    where = f"{where}: control.hinf_*"
    gamma_opt = optimal_gamma(P, where)
    gamma = options.hinf_gamma_margin * gamma_opt
    Ak, Bk, Ck, Dk = _suboptimal_controller(P, gamma)
    K = control.ss(Ak, Bk, Ck, Dk)
    closed_loop = P.lft(K)
    if np.max(np.linalg.eigvals(closed_loop.A).real) >= 0:
        raise InputError(f"{where}: the synthesised controller does not stabilise the loop")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the weights' slow pole sits near the imaginary axis
        norm = float(control.norm(closed_loop, "inf"))
        joint = control.ss([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]], np.eye(2), np.zeros((2, 1)))
        gain_margin, phase_margin, _, crossover = control.margin(-(K * joint))
    if not norm < gamma:
        raise InputError(f"{where}: closed-loop norm {norm:.4g} is not below gamma {gamma:.4g}")
    Kd = control.c2d(K, Te, "tustin")
    figures = map(_significant, (gamma_opt, gamma, norm, phase_margin, crossover, gain_margin))
    return HinfDesign(*figures, tuple(map(_rounded, (Ak, Bk, Ck, Dk))),
                      tuple(map(_rounded, (Kd.A, Kd.B, Kd.C, Kd.D))), Te)


#: Significant digits the design keeps, relative to each matrix's largest entry. SB10FD's
#: realisation of the controller is ill-conditioned: two BLAS builds (one CPU with AVX-512, one
#: without) agreed to 4e-11 of it. Rounded to 1e-8, the controller (changed by at most 5e-9 of
#: it) and so the generated C are the same on every machine, as `generated/` must be.
DESIGN_DIGITS = 8


def _rounded(matrix) -> np.ndarray:
    """``matrix`` rounded to :data:`DESIGN_DIGITS` digits of its largest entry, read-only (the
    design is shared by every caller of its cache)."""
    rounded = np.array(matrix, dtype=float)
    largest = float(np.abs(rounded).max(initial=0.0))
    if largest > 0:
        quantum = 10.0 ** (math.floor(math.log10(largest)) - DESIGN_DIGITS)
        rounded = np.round(rounded / quantum) * quantum
    rounded.setflags(write=False)
    return rounded


def _significant(value: float) -> float:
    """A figure of the design as the manifest records it: :data:`DESIGN_DIGITS` digits."""
    return float(f"{value:.{DESIGN_DIGITS}g}")


def signed_power(z: ca.SX, exponent: float) -> ca.SX:
    """``sign(z)|z|^a``: the real fractional power of eq. (34), defined for negative z."""
    return ca.sign(z) * ca.fabs(z) ** exponent


def saturation(z: ca.SX) -> ca.SX:
    """sat(z): z clipped to [−1, 1], the boundary-layer replacement of sign(z)."""
    return ca.fmin(1.0, ca.fmax(-1.0, z))


def smoothstep(z: ca.SX) -> ca.SX:
    """0 below 0, 1 above 1, 3z² − 2z³ between: continuous with its derivative."""
    u = ca.fmin(1.0, ca.fmax(0.0, z))
    return u * u * (3.0 - 2.0 * u)


class ControlLaws:
    """The laws of §3 for ``arm``, each a cached CasADi Function (dense column vectors)."""

    def __init__(self, arm: SerialArm, options: ControlOptions | None = None):
        self.arm = arm
        self.options = options if options is not None else ControlOptions()
        self.nj = arm.n
        if len(self.options.tau_max) != arm.n:
            raise ValueError(f"tau_max has {len(self.options.tau_max)} entries for an arm of"
                             f" {arm.n} joints")

    @cached_property
    def hinf(self) -> HinfDesign:
        return design_hinf(self.options, self.arm.Te)

    @cached_property
    def feedback_linearisation(self) -> ca.Function:
        """(theta, omega, v, rho) -> tau = (I − ρ̃)⁻¹ (D v + C ω + g), ρ̃ = clip(ρ, 0, bound)."""
        theta, omega = ca.SX.sym("theta", self.nj), ca.SX.sym("omega", self.nj)
        v, rho = ca.SX.sym("v", self.nj), ca.SX.sym("rho", self.nj)
        healthy = self.arm.inverse_dynamics(theta, omega, v)
        kept = 1.0 - ca.fmin(self.options.loss_bound, ca.fmax(0.0, rho))
        return ca.Function("feedback_linearisation", [theta, omega, v, rho], [healthy / kept],
                           ["theta", "omega", "v", "rho"], ["tau"])

    @cached_property
    def hinf_law(self) -> ca.Function:
        """(xc, e, edot) -> (xc_next, v_fb): the discrete H∞ controller of each joint."""
        Ad, Bd, Cd, Dd = (ca.DM(M) for M in self.hinf.discrete)
        order = self.hinf.order
        xc = ca.SX.sym("xc", order * self.nj)
        e, edot = ca.SX.sym("e", self.nj), ca.SX.sym("edot", self.nj)
        xc_next, v = [], []
        for j in range(self.nj):
            xj, yj = xc[j * order:(j + 1) * order], ca.vertcat(e[j], edot[j])
            xc_next.append(Ad @ xj + Bd @ yj)
            v.append(Cd @ xj + Dd @ yj)
        return ca.Function("hinf_law", [xc, e, edot], [ca.vertcat(*xc_next), ca.vertcat(*v)],
                           ["xc", "e", "edot"], ["xc_next", "v_fb"])

    def smoothed_command(self, v_last, v_law):
        """(command, memory): the sliding-mode command through a first-order low-pass of time
        constant ``ftc_smoothing`` (exact discretisation at Te), clipped to the accelerations
        the state accepts, and what the state keeps of it (None without the low-pass: the
        controller's state then has no ``v_ftc``). The boundary layer's gain (ntsm_gain /
        ntsm_boundary = 800 rad/s² per rad) passes the estimate's sample-to-sample noise into
        the torque; a low-pass of 20 ms takes out most of what changes within 21 samples and
        slows the law's response to a fault by about as much (docs/control.md)."""
        T = self.options.ftc_smoothing
        if T == 0:
            return v_law, None  # nothing to remember: the state has no such field
        a = math.exp(-self.arm.Te / T)
        v = ca.fmin(ca.fmax(a * v_last + (1.0 - a) * v_law, -ACCELERATION_LIMIT),
                    ACCELERATION_LIMIT)
        return v, v

    @property
    def limits_torque(self) -> bool:
        """Whether ``tau_max`` is below the range the C accepts anyway (the default): only
        then can an actuator saturate, and the H∞ states need their anti-windup."""
        return min(self.options.tau_max) < TORQUE_LIMIT

    def torque_limit(self, tau):
        """τ clipped per actuator to ±``tau_max``: what every law's torque becomes, so what the
        filter is told was applied. The default, the range the C accepts, also keeps τ inside
        the next step's contract (a compensation 1 / (1 − ρ̃) of a wild loss estimate would
        ask for more)."""
        limit = ca.DM(self.options.tau_max)
        return ca.fmin(ca.fmax(tau, -limit), limit)

    def sliding_mode_law(self, surface: str) -> ca.Function:
        """(e, edot, alpha_ref) -> v, the acceleration the sliding-mode law asks for.

        ``surface="terminal"`` is the NTSMC of eqs. (34), (35), (40) with b(x) = D⁻¹:
        ``v = θ̈d − β (q/p) ė^(2 − p/q) − (l + η) sat(s/φ)``; ``surface="linear"`` is the
        conventional SMC, ``v = θ̈d − λ ė − k sat(s/φ)``. Feeding v through
        :attr:`feedback_linearisation` with ρ̂ gives the fault-tolerant torque of eq. (40).
        """
        o = self.options
        e, edot = ca.SX.sym("e", self.nj), ca.SX.sym("edot", self.nj)
        alpha_ref = ca.SX.sym("alpha_ref", self.nj)
        if surface == "terminal":
            ratio = o.ntsm_p / o.ntsm_q
            s = e + signed_power(edot, ratio) / o.ntsm_beta
            v = (alpha_ref - o.ntsm_beta / ratio * signed_power(edot, 2.0 - ratio)
                 - o.ntsm_gain * saturation(s / o.ntsm_boundary))
            name = "ntsm_law"
        elif surface == "linear":
            s = edot + o.smc_lambda * e
            v = alpha_ref - o.smc_lambda * edot - o.smc_gain * saturation(s / o.smc_boundary)
            name = "smc_law"
        else:
            raise ValueError(f"unknown sliding surface {surface!r}")
        return ca.Function(name, [e, edot, alpha_ref], [ca.densify(v)],
                           ["e", "edot", "alpha_ref"], ["v"])

    @cached_property
    def ntsm_law(self) -> ca.Function:
        return self.sliding_mode_law("terminal")

    @cached_property
    def smc_law(self) -> ca.Function:
        return self.sliding_mode_law("linear")

    @cached_property
    def fuzzy_switch(self) -> ca.Function:
        """(residual, held, armed, threshold) -> (held_next, membership, phi1), eqs. (25), (26).

        The residual of actuator j is the detector's, ρ̂j less three of its standard
        deviations (docs/estimation.md). What the membership reads is a *held* residual,
        ``h(k) = max(armed · ε(k), h(k−1) − r Te)``: it follows a rise at once but falls at
        most at the recovery rate r. The membership of "normal" is
        ``μ = 1 − smoothstep((h − T) / (b T))`` (T the detection threshold, b the band): 1 up to
        the threshold, so the switch never moves without an alarm, 0 from (1 + b) T on, C¹ in
        between. φ1 = min_j μj and φ2 = 1 − φ1 are defined for every input (no rule weights
        to normalise). After a recovery φ1 climbs back to 1 in b T / r seconds (5 s at the
        defaults), monotonically: noise on ρ̂ can delay the return but not make φ1 oscillate,
        since h never falls faster than r. ``armed`` is 0 during the detector's warm-up.
        """
        o = self.options
        residual, held = ca.SX.sym("residual", self.nj), ca.SX.sym("held", self.nj)
        armed, threshold = ca.SX.sym("armed"), ca.SX.sym("threshold")
        held_next = ca.fmax(armed * ca.fmax(residual, 0.0),
                            ca.fmax(0.0, held - o.switch_recovery_rate * self.arm.Te))
        # The floor keeps μ defined for a zero threshold (hrftc_init refuses one anyway).
        width = ca.fmax(o.switch_band * threshold, 1e-12)
        membership = 1.0 - smoothstep((held_next - threshold) / width)
        phi1 = ca.mmin(membership)
        return ca.Function("fuzzy_switch", [residual, held, armed, threshold],
                           [held_next, membership, phi1],
                           ["residual", "held", "armed", "threshold"],
                           ["held_next", "membership", "phi1"])

    @cached_property
    def rejoin(self) -> ca.Function:
        """(rejoin, x_hat, x_hat_last, x_ref) -> (rejoin_next, offset, jumped): the reference
        the laws track, re-joined from where the arm is after its estimate jumped.

        When the sensors come back after a blackout (or ``hrftc_step`` recovers its state), the
        estimate jumps to where the arm drifted, rad away from the reference: fed to the laws
        at once, that error saturates them and winds up the H∞ integrator (a 10 s blackout
        left 8 rad, and the arm overshot by 4 rad on its way back). Instead, when any θ̂j or
        ω̂j moves by more than ``rejoin_jump`` in one sample (never a motion: that is 1000
        rad/s or 1000 rad/s²), every joint j tracks θdj + oj(t), where o is the quintic that
        starts at the joint's error (e0, ė0, zero acceleration) and reaches 0 with zero
        velocity and acceleration after ``rejoin_time``; then o is 0 exactly, as it is in
        every run without a jump. ``rejoin`` holds (e0, ė0, time since the jump) per joint; ``offset`` is
        [o; ȯ; ö], added to the reference's angle, velocity and acceleration; ``jumped`` (1/0
        per joint) restarts that joint's H∞ states, whose memory of the error before the jump
        would push the arm off the re-join (a 0.25 rad overshoot after a blackout). While a
        joint re-joins, the controller step drives it by the sliding-mode law.
        """
        o, Te, n = self.options, self.arm.Te, self.nj
        memory = ca.SX.sym("rejoin", 3 * n)
        x_hat, x_last, x_ref = (ca.SX.sym(name, 2 * n)
                                for name in ("x_hat", "x_hat_last", "x_ref"))
        T = o.rejoin_time
        e0, v0, elapsed, offsets, jumps = [], [], [], [[], [], []], []
        # One joint's jump re-joins them all: their estimates drifted with it (by less, and an
        # error under rejoin_jump took the H∞ law more than a second to take back).
        jumped = ca.mmax(ca.fabs(x_hat - x_last)) > o.rejoin_jump
        for j in range(n):
            p0 = ca.if_else(jumped, x_hat[j] - x_ref[j], memory[j])
            q0 = ca.if_else(jumped, x_hat[n + j] - x_ref[n + j], memory[n + j])
            t = ca.if_else(jumped, 0, memory[2 * n + j])
            jumps.append(jumped)
            # The quintic from (p0, q0, 0) at t = 0 to (0, 0, 0) at t = T.
            c3 = -(10 * p0 + 6 * q0 * T) / T ** 3
            c4 = (15 * p0 + 8 * q0 * T) / T ** 4
            c5 = -(6 * p0 + 3 * q0 * T) / T ** 5
            active = t < T
            value = p0 + t * (q0 + t * t * (c3 + t * (c4 + t * c5)))
            rate = q0 + t * t * (3 * c3 + t * (4 * c4 + t * 5 * c5))
            acceleration = t * (6 * c3 + t * (12 * c4 + t * 20 * c5))
            for part, v in zip(offsets, (value, rate, acceleration)):
                part.append(ca.if_else(active, v, 0))
            e0.append(p0)
            v0.append(q0)
            elapsed.append(ca.if_else(active, t + Te, T))  # held at T: inactive
        return ca.Function("rejoin", [memory, x_hat, x_last, x_ref],
                           [ca.vertcat(*e0, *v0, *elapsed),
                            ca.vertcat(*offsets[0], *offsets[1], *offsets[2]), ca.vertcat(*jumps)],
                           ["rejoin", "x_hat", "x_hat_last", "x_ref"],
                           ["rejoin_next", "offset", "jumped"])

    def functions(self) -> tuple[ca.Function, ...]:
        return (self.feedback_linearisation, self.hinf_law, self.ntsm_law, self.smc_law,
                self.fuzzy_switch)
