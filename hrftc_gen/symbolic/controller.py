"""The whole controller for one sample: filter, detector, switch and laws in one Function.

One call per sample k takes the measurement y(k) and the reference (θd, θ̇d, θ̈d at k) and
returns the torque τ(k) to hold over the next sample:

1. the filter step (AJUKF or JUKF) with τ(k−1) and y(k) gives x̂(k), ρ̂(k);
2. the detector: the filter's residual εj (ρ̂j less three of its standard deviations, a lower
   confidence bound of the loss), alarm when εj > threshold once the warm-up is over;
3. the fuzzy switch gives φ1 from the held residuals (:meth:`ControlLaws.fuzzy_switch`);
4. τ = φ1 τH∞ + φ2 τFTC (eq. 26): τH∞ linearises the healthy arm for θ̈d + vH∞,
   τFTC linearises and compensates ρ̃ (eq. 40) for the sliding-mode law's v. ρ̃j is ρ̂j
   weighted by 1 − μj, the membership of "actuator j is faulty", so only diagnosed losses
   are compensated and a healthy actuator's ρ̂ noise never reaches the torque.

The state (filter, H∞ states, held residuals, last torque, and the settings fixed at init) is
one flat vector in the Functions and a struct of named arrays in C; :attr:`ControllerStep.layout`
is the one description both follow. The first step predicts from the initial estimate with
τ = 0 over one sample, then takes y(0): every step is the same computation.

The law is a run-time setting (``law``, an index into :data:`~hrftc_gen.symbolic.control.LAWS`):
``hrftc`` switches, ``hinf`` holds φ1 = 1, ``ntsm-ftc`` and ``smc-ftc`` hold φ1 = 0 with the
terminal or the linear sliding surface.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np

from . import contract as accepted
from .control import LAWS, ControlLaws
from .estimation import FilterStep, measured_channels


def log_outputs(joints: int) -> tuple[tuple[str, int], ...]:
    """The step's logged outputs after the next state and the torque, with their sizes, on an
    arm of ``joints`` (2 ``joints`` measured channels)."""
    m = 2 * joints
    return (("x_hat", m), ("rho_hat", joints), ("residual", joints),
            ("alarm", joints), ("phi1", 1), ("active_law", 1), ("nis", 1),
            ("guards", 2), ("jumps", joints), ("gated", m), ("gate_count", m))


def struct_outputs(joints: int) -> tuple[tuple[str, int], ...]:
    """What the C struct ``hrftc_output`` holds: the torque, then the logs."""
    return (("tau", joints),) + log_outputs(joints)


#: rad (angles), rad/s (velocities): ``hrftc_step`` counts its state unusable, and recovers it,
#: when a measured channel and the reference agree and the estimate contradicts both: farther
#: than this from the measurement, and farther from the reference than the measurement is by
#: more than this. A sensor glitch is the other way round (the estimate and the reference
#: agree), which the filter's gate handles. A run's angle estimate follows its measurement
#: within a few of the noise's standard deviations (mrad); a velocity estimate fed torques the
#: arm did not get (verify's open trajectory, the JUKF) was 1 rad/s off.
CONTRADICTED = {"angle": 1.0, "velocity": 10.0}

#: Values of the ``active_law`` output.
ACTIVE_HINF, ACTIVE_FTC, ACTIVE_BLEND = 0.0, 1.0, 2.0


@dataclass(frozen=True)
class Field:
    name: str
    size: int
    doc: str


@dataclass(frozen=True)
class ControllerStep:
    """The controller step around ``filter`` (a joint filter: it must estimate ρ)."""

    filter: FilterStep
    laws: ControlLaws
    name: str  # of the step Function; the init Function is ``name`` with "step" -> "init"

    def __post_init__(self):
        if not self.filter.options.joint:
            raise ValueError(f"{self.filter.name}: the controller needs a filter that estimates ρ")

    @property
    def nj(self) -> int:
        return self.filter.nj

    @property
    def log_outputs(self) -> tuple[tuple[str, int], ...]:
        return log_outputs(self.nj)

    @property
    def struct_outputs(self) -> tuple[tuple[str, int], ...]:
        return struct_outputs(self.nj)

    @property
    def init_name(self) -> str:
        return self.name.replace("step", "init")

    @cached_property
    def layout(self) -> tuple[Field, ...]:
        n, order, nj, m = self.filter.n, self.laws.hinf.order, self.nj, self.filter.nx
        sigmas = f"{self.filter.options.residual_sigmas:g}"
        return (
            Field("x_hat", n, "filter estimate [theta; omega; rho]"),
            Field("P", n * n, "its covariance, column-major"),
            Field("Q_hat", n * n, "estimated process noise covariance"),
            Field("R_hat", m * m, "estimated measurement noise covariance"),
            Field("stats", self.filter.n_stats, "the filter's adaptation memory"),
            Field("k", 1, "filter steps taken"),
            Field("tau", nj, "torque of the last step, applied until the next"),
            Field("xc", order * nj, "H-infinity controller states, per joint"),
            *([Field("v_ftc", nj,
                     "rad/s^2: the sliding-mode law's command, low-pass filtered")]
              if self.laws.options.ftc_smoothing > 0 else []),
            Field("held", nj, "held residuals the switch reads"),
            Field("rejoin", 3 * nj,
                  "re-join of the reference after a jump of the estimate: error, rate, time"),
            Field("threshold", 1,
                  f"detection threshold on the residual (rho_hat_j less {sigmas} sd)"),
            Field("warmup", 1, "s: no alarm before this time"),
            Field("law", 1, "0 hrftc, 1 hinf, 2 ntsm-ftc, 3 smc-ftc"),
            Field("start", 3, "P0, Q0, R0 of init: what a recovery restarts the filter from"),
            Field("gate_count", m,
                  "samples each measurement channel was left out (gated or not delivered)"),
        )

    @property
    def size(self) -> int:
        return sum(f.size for f in self.layout)

    @cached_property
    def field_contracts(self) -> dict[str, tuple[tuple[int, accepted.Accepted], ...]]:
        """What the C accepts for each field of the state, as (size, Accepted) segments."""
        specs = {**accepted.filter_state(self.filter.n, self.nj), **accepted.state_fields(self.nj),
                 "law": accepted.law_choice(len(LAWS))}
        out = {}
        for f in self.layout:
            spec = specs[f.name]
            out[f.name] = ((f.size, spec),) if isinstance(spec, accepted.Accepted) else spec
            assert sum(size for size, _ in out[f.name]) == f.size, f.name
        return out

    @cached_property
    def state_contract(self) -> tuple[tuple[int, accepted.Accepted], ...]:
        """What the C accepts for the state, field by field as :attr:`layout` runs."""
        return tuple(segment for f in self.layout for segment in self.field_contracts[f.name])

    @cached_property
    def _saturations(self) -> dict[str, ca.Function]:
        """Per written field, value -> value inside its contract (see :meth:`within_contract`),
        in SX: comparisons, no libm calls (fmin and fmax cost ten times as much)."""

        def clip(v, low, high):
            return ca.if_else(v < low, low, ca.if_else(v > high, high, v))

        def diagonal(m):
            return [i * (m + 1) for i in range(m)]

        out = {}
        for name in ("P", "Q_hat", "R_hat"):
            (size, spec), = self.field_contracts[name]
            x = ca.SX.sym(name, size)
            m, fit = spec.square, spec.high * (1 - 1e-12)  # the margin: the product's last ulp
            if name == "P":
                # Scaled as a whole until its Frobenius norm, which bounds every entry, fits
                # (the largest diagonal entry would bound them only while P is positive
                # semidefinite); a diagonal entry rounded below 0 (a P collapsed to 1e-26) is 0.
                norm2 = ca.dot(x, x)
                v = x * ca.if_else(norm2 > fit ** 2, fit / ca.sqrt(norm2), 1)
                v = ca.vertcat(*[ca.if_else(v[i] < 0, 0, v[i]) if i in diagonal(m) else v[i]
                                 for i in range(size)])
            else:
                # The noise estimates are diagonal and floored at noise_floor by the filter;
                # the losses' block of Q-hat is Q0's, kept: the adapted entries below fit.
                adapted = diagonal(m)[:self.filter.nx]
                v = ca.vertcat(*[ca.if_else(x[i] > fit, fit, x[i]) if i in adapted else x[i]
                                 for i in range(size)])
            out[name] = ca.Function(f"within_{name}", [x], [v])
        x = ca.SX.sym("x_hat", self.filter.n)
        segments, start = [], 0
        for n, spec in self.field_contracts["x_hat"]:
            segments.append(clip(x[start:start + n], spec.low, spec.high))
            start += n
        out["x_hat"] = ca.Function("within_x_hat", [x], [ca.vertcat(*segments)])
        # The memory: its parts normalised by the filter's own uncertainty grow without bound
        # with a covariance of 1e-16, and an absurd memory handed in (every entry at 1e12)
        # makes the residuals' moments overflow. When any entry leaves the range the memory
        # restarts from 0, as at init: one sum of squares instead of a comparison per entry.
        x = ca.SX.sym("stats", self.filter.n_stats)
        keep = ca.dot(x, x) <= accepted.MEMORY.high ** 2
        out["stats"] = ca.Function("within_stats", [x], [ca.if_else(keep, x, 0)])
        return out

    def within_contract(self, parts: dict) -> dict:
        """The fields of a state a step or init writes (``parts``, by name), brought inside
        :attr:`state_contract`, so that whatever ``init`` and ``function`` write the next step
        accepts: the estimate clipped to its ranges; P scaled as a whole until its Frobenius
        norm fits (which keeps a positive definite P so) and its diagonal kept at 0 or above;
        the adapted diagonal of the noise estimates clipped; the memory restarted from 0, as at
        init, when an entry overflows. A run of the filter stays far inside the ranges, where this
        is the identity to the bit; it matters when the settings or the data are extreme (a Q0
        of 1e6 on P0 = 10, P0 = Q0 = R0 = 1e-16). The other fields are counts, copies of
        checked settings, the torque (clipped where it is computed) and bounded controller
        states."""
        return {name: (self._saturations[name](value) if name in self._saturations else value)
                for name, value in parts.items()}

    def offsets(self) -> dict[str, slice]:
        out, start = {}, 0
        for f in self.layout:
            out[f.name] = slice(start, start + f.size)
            start += f.size
        return out

    def split(self, state):
        """The named parts of a flat state (CasADi or numpy)."""
        return {name: state[part] for name, part in self.offsets().items()}

    def _start(self, x_hat0, P0, Q0, R0, threshold, warmup, law) -> dict:
        """The parts of a state at start (init's, a recovery's): the filter at [x_hat0; 0]
        with P0 I, Q0 I, R0 I and the settings; the parts not named here start at 0."""
        n, nx = self.filter.n, self.filter.nx
        return self.within_contract({
            "x_hat": ca.vertcat(x_hat0, ca.SX.zeros(n - nx)),
            "P": ca.vec(P0 * ca.SX.eye(n)), "Q_hat": ca.vec(Q0 * ca.SX.eye(n)),
            "R_hat": ca.vec(R0 * ca.SX.eye(nx)),
            "threshold": threshold, "warmup": warmup, "law": law,
            "start": ca.vertcat(P0, Q0, R0),
            # no re-join under way: its time since the jump at its end
            "rejoin": ca.vertcat(ca.SX.zeros(nx),
                                 self.laws.options.rejoin_time * ca.SX.ones(self.nj))})

    @cached_property
    def init(self) -> ca.Function:
        """(x_hat0, P0, Q0, R0, threshold, warmup, law) -> state: the filter starts at
        [x_hat0; 0] with P0 I, Q0 I, R0 I, every other state at 0."""
        x0 = ca.SX.sym("x_hat0", self.filter.nx)
        P0, Q0, R0 = ca.SX.sym("P0"), ca.SX.sym("Q0"), ca.SX.sym("R0")
        threshold, warmup, law = ca.SX.sym("threshold"), ca.SX.sym("warmup"), ca.SX.sym("law")
        parts = self._start(x0, P0, Q0, R0, threshold, warmup, law)
        state = ca.vertcat(*[parts.get(f.name, ca.SX.zeros(f.size)) for f in self.layout])
        return ca.Function(self.init_name, [x0, P0, Q0, R0, threshold, warmup, law],
                           [ca.densify(state)],
                           ["x_hat0", "P0", "Q0", "R0", "threshold", "warmup", "law"], ["state"])

    @property
    def recover_name(self) -> str:
        return self.name.replace("step", "recover")

    #: What a recovery puts in a setting it cannot read. Such a state is not recoverable (the
    #: settings are the caller's, never guessed): these only let the safe torque be computed,
    #: and compensate no loss (law hinf).
    UNREADABLE_SETTINGS = {"threshold": 1.0, "warmup": 0.0, "law": 1.0,
                           "start": ca.DM([10.0, 1e-10, 0.01])}  # the paper's start: in range
    SETTINGS = tuple(UNREADABLE_SETTINGS)

    @cached_property
    def recover(self) -> ca.Function:
        """(state, usable, y, theta_ref, omega_ref, alpha_ref) -> (state_next, tau, logs...), as
        :attr:`function`: the step of a state it cannot use, re-initialised from the
        measurement (a covariance reset) instead of filtered.

        ``usable`` marks, entry by entry, what of the state passed its contract, and ``state``
        holds 0 wherever it did not (``hrftc_step`` prepares both). The filter restarts as init
        starts it, from the state's ``start`` (P0, Q0, R0), but at the measurement: x̂ = y on
        every channel measured, with R0 as its variance; the old estimate where a channel is
        not measured and the estimate is usable, else the reference, with P0. Kept: the
        diagnosed losses where they are valid (in [0, 1)), with their old variance when that is
        usable and below P0 (else 0 with P0), the held residuals (so the switch and the
        compensation) clipped to [0, 1], the low-passed sliding-mode command where the state
        has one (0 where unusable), the gate counts. Restarted as at init: the noise
        estimates (Q0 I, R0 I: an adapted estimate from a corrupted memory is not to be
        trusted), the filter's memory and clock (so the detector's warm-up runs again), the H∞
        states. From that estimate the detector, switch and laws decide the torque as in a
        step, the laws re-joining the reference from where the arm is measured
        (:meth:`ControlLaws.rejoin`). No filter step: the measurement is the estimate, and a
        recovery costs less than a step."""
        n, m, nj = self.filter.n, self.filter.nx, self.nj
        state, usable = ca.SX.sym("state", self.size), ca.SX.sym("usable", self.size)
        y = ca.SX.sym("y", m)
        theta_ref, omega_ref, alpha_ref = (ca.SX.sym(name, nj)
                                           for name in ("theta_ref", "omega_ref", "alpha_ref"))
        s, u = self.split(state), self.split(usable)

        def kept(name, default):  # the field where usable, else the default (s is 0 there)
            return s[name] + (1 - u[name]) * default

        settings = {name: kept(name, value) for name, value in self.UNREADABLE_SETTINGS.items()}
        P0, Q0, R0 = ca.vertsplit(settings["start"])
        parts = self._start(ca.SX.zeros(m), P0, Q0, R0, settings["threshold"],
                            settings["warmup"], settings["law"])
        if "v_ftc" in s:  # kept where usable (else 0): no dip in a sliding-mode torque
            parts["v_ftc"] = s["v_ftc"]
        measured = measured_channels(y)
        x_old = kept("x_hat", ca.vertcat(theta_ref, omega_ref, ca.SX.zeros(n - m)))
        x_hat, variances = [], []
        for i in range(m):
            x_hat.append(ca.if_else(measured[i], y[i], x_old[i]))
            variances.append(ca.if_else(measured[i], R0, P0))
        for j in range(m, n):
            rho, old = s["x_hat"][j], s["P"][j * (n + 1)]
            valid = u["x_hat"][j] * (rho >= 0) * (rho < 1)
            x_hat.append(valid * rho)
            variances.append(ca.if_else(valid * u["P"][j * (n + 1)] * (old > 0) * (old < P0),
                                        old, P0))
        held = s["held"]
        x_ref = ca.vertcat(theta_ref, omega_ref)
        parts.update(self.within_contract({
            "x_hat": ca.vertcat(*x_hat), "P": ca.vec(ca.diag(ca.vertcat(*variances))),
            "held": ca.if_else(held > 1, 1, ca.if_else(held < 0, 0, held)),
            "rejoin": ca.vertcat(*[x_hat[i] - x_ref[i] for i in range(m)],
                                 ca.SX.zeros(nj)),  # the laws re-join from here
            "xc": ca.SX.zeros(self.laws.hinf.order * nj),
            "k": ca.SX(1),  # as after init's first step
            "gate_count": s["gate_count"]}))
        x_new = parts["x_hat"]
        sd = ca.sqrt(ca.diag(ca.reshape(parts["P"], n, n))[m:])
        residual = x_new[m:] - self.filter.options.residual_sigmas * sd
        decided, logs = self._decide(parts, x_new, residual, parts["k"], theta_ref, omega_ref,
                                     alpha_ref)
        gated = ca.if_else(measured, 0, 2)
        parts.update(self.within_contract({**decided,
                                           "gate_count": s["gate_count"] + (gated > 0)}))
        logs.update(residual=residual, nis=0, guards=ca.SX.zeros(2), jumps=ca.SX.zeros(nj),
                    gated=gated, gate_count=parts["gate_count"])
        state_next = ca.vertcat(*[parts.get(f.name, ca.SX.zeros(f.size)) for f in self.layout])
        return ca.Function(
            self.recover_name, [state, usable, y, theta_ref, omega_ref, alpha_ref],
            [ca.densify(v) for v in [state_next, decided["tau"]]
             + [logs[name] for name, _ in self.log_outputs]],
            ["state", "usable", "y", "theta_ref", "omega_ref", "alpha_ref"],
            ["state_next", "tau"] + [name for name, _ in self.log_outputs])

    @cached_property
    def function(self) -> ca.Function:
        """(state, y, theta_ref, omega_ref, alpha_ref) -> (state_next, tau, logs...)."""
        n, m = self.filter.n, self.filter.nx
        state = ca.MX.sym("state", self.size)
        y = ca.MX.sym("y", m)
        theta_ref, omega_ref, alpha_ref = (ca.MX.sym(name, self.nj)
                                           for name in ("theta_ref", "omega_ref", "alpha_ref"))
        s = self.split(state)
        P, Q_hat = ca.reshape(s["P"], n, n), ca.reshape(s["Q_hat"], n, n)
        R_hat = ca.reshape(s["R_hat"], m, m)
        (x_hat, P_next, Q_next, R_next, stats, k, nis, guards, jumps, gated, residual
         ) = self.filter.function(s["x_hat"], P, Q_hat, R_hat, s["stats"], s["k"], s["tau"], y)

        # The laws act on the estimate within its contract (as the next step reads it), so the
        # re-join's errors, taken from it, are within theirs.
        x_hat = self.within_contract({"x_hat": x_hat})["x_hat"]
        decided, logs = self._decide(s, x_hat, residual, k, theta_ref, omega_ref, alpha_ref)
        parts = self.within_contract({"P": ca.vec(P_next), "Q_hat": ca.vec(Q_next),
                                      "R_hat": ca.vec(R_next), "stats": stats, "k": k, **decided,
                                      "gate_count": s["gate_count"] + (gated > 0)})
        parts["x_hat"] = x_hat
        state_next = ca.vertcat(*[parts.get(f.name, s[f.name]) for f in self.layout])
        logs.update(residual=residual, nis=nis, guards=guards, jumps=jumps, gated=gated,
                    gate_count=parts["gate_count"])
        return ca.Function(
            self.name, [state, y, theta_ref, omega_ref, alpha_ref],
            [state_next, decided["tau"]] + [logs[name] for name, _ in self.log_outputs],
            ["state", "y", "theta_ref", "omega_ref", "alpha_ref"],
            ["state_next", "tau"] + [name for name, _ in self.log_outputs])

    def _decide(self, s: dict, x_hat, residual, k, theta_ref, omega_ref, alpha_ref):
        """Steps 2-4 of the module's docstring, from the estimate x̂ = [θ̂; ω̂; ρ̂] at k and the
        detector's residual: the parts of the next state they write (tau, xc, held, rejoin) and
        their logs. ``s`` is the state's parts (its x̂ the estimate at k − 1)."""
        laws, nj, nx = self.laws, self.nj, self.filter.nx
        zeros = type(x_hat).zeros
        theta, omega, rho_hat = x_hat[:nj], x_hat[nj:nx], x_hat[nx:]
        t = (k - 1) * self.filter.arm.Te  # the first step estimates x(0)
        armed = t >= s["warmup"] - 1e-12
        alarm = armed * (residual > s["threshold"])
        held, membership, phi1_switch = laws.fuzzy_switch(residual, s["held"], armed,
                                                          s["threshold"])
        law = s["law"]
        phi1 = ca.if_else(law == 0, phi1_switch, ca.if_else(law == 1, 1.0, 0.0))

        # The reference the laws track: re-joined from where the arm is after a jump of the
        # estimate (a re-acquisition), the reference itself otherwise.
        rejoin, offset, jumped = laws.rejoin(s["rejoin"], x_hat[:nx], s["x_hat"][:nx],
                                             ca.vertcat(theta_ref, omega_ref))
        order = laws.hinf.order
        xc_last = ca.vertcat(*[ca.if_else(jumped[j], zeros(order),
                                          s["xc"][j * order:(j + 1) * order])
                               for j in range(nj)])
        e = theta - (theta_ref + offset[:nj])
        edot = omega - (omega_ref + offset[nj:2 * nj])
        alpha_d = alpha_ref + offset[2 * nj:]
        xc, v_hinf = laws.hinf_law(xc_last, e, edot)
        v_law = ca.if_else(law == 3, laws.smc_law(e, edot, alpha_d),
                           laws.ntsm_law(e, edot, alpha_d))
        v_ftc, v_kept = laws.smoothed_command(s.get("v_ftc"), v_law)
        compensated = (1.0 - membership) * rho_hat
        tau_hinf = laws.feedback_linearisation(theta, omega, alpha_d + v_hinf,
                                               zeros(nj))
        tau_ftc = laws.feedback_linearisation(theta, omega, v_ftc, compensated)
        # While a joint re-joins, the sliding-mode law holds it on the re-joined reference: the
        # coupling of a fast re-join disturbs the other joints more than the H∞ law rejects.
        T = laws.options.rejoin_time
        phi = ca.vertcat(*[ca.if_else(rejoin[2 * nj + j] < T, 0.0, phi1)
                           for j in range(nj)])
        wanted = phi * tau_hinf + (1.0 - phi) * tau_ftc
        tau = laws.torque_limit(wanted)
        if laws.limits_torque:
            # Anti-windup: while an actuator saturates, the H∞ states hold (conditional
            # integration); the arm cannot follow what they would integrate.
            saturated = ca.mmax(ca.fabs(wanted - tau)) > 0
            xc = ca.if_else(saturated, xc_last, xc)
        active = ca.if_else(phi1 >= 1.0, ACTIVE_HINF,
                            ca.if_else(phi1 <= 0.0, ACTIVE_FTC, ACTIVE_BLEND))

        kept = {} if v_kept is None else {"v_ftc": v_kept}
        return ({"tau": tau, "xc": xc, **kept, "held": held, "rejoin": rejoin},
                {"x_hat": x_hat[:nx], "rho_hat": rho_hat, "alarm": alarm, "phi1": phi1,
                 "active_law": active})

    @property
    def hold_name(self) -> str:
        return self.name.replace("step", "hold")

    @cached_property
    def hold(self) -> ca.Function:
        """state -> tau: the safe torque ``hrftc_step`` holds while it rejects its input.

        Gravity compensation at the last accepted estimate, g(θ̂) / (1 − ρ̃), with ρ̃ the losses
        the switch has diagnosed (none under the hinf law, which never compensates): the arm is
        held up, a faulty actuator too, and its friction brings it to rest. Holding the last
        torque would keep pushing along a trajectory the controller no longer follows; zero
        torque would let the arm fall.
        """
        n, laws, nj = self.filter.n, self.laws, self.nj
        state = ca.MX.sym("state", self.size)
        s = self.split(state)
        theta, rho_hat = s["x_hat"][:nj], s["x_hat"][self.filter.nx:n]
        _, membership, _ = laws.fuzzy_switch(ca.MX.zeros(nj), s["held"], 0.0,
                                             s["threshold"])
        diagnosed = ca.if_else(s["law"] == 1, ca.MX.zeros(nj), (1.0 - membership) * rho_hat)
        tau = laws.feedback_linearisation(theta, ca.MX.zeros(nj), ca.MX.zeros(nj),
                                          diagnosed)
        return ca.Function(self.hold_name, [state], [laws.torque_limit(tau)], ["state"], ["tau"])

    def initial_state(self, x_hat0, P0: float, Q0: float, R0: float, threshold: float,
                      warmup: float, law: str) -> np.ndarray:
        """The init Function evaluated in Python (the symbolic twin of ``hrftc_init``)."""
        return np.asarray(self.init(x_hat0, P0, Q0, R0, threshold, warmup,
                                    LAWS.index(law))).ravel()


#: How verify's run starts the controller (after x̂0 = y(0)): P0, Q0, R0 (the paper's
#: unknown-noise start), threshold, warm-up; the law is hrftc (code 0).
TRAJECTORY_START = (10.0, 1e-10, 0.01, 0.04, 2.0)


def trajectory_start(step: ControllerStep) -> tuple[float, ...]:
    """:data:`TRAJECTORY_START` for an adaptive filter; a filter with fixed noise (the JUKF) is
    given the run's own, 1e-5 (with Q0 = 1e-10 it trusts its model, and on an arm other than
    the A465 verify's run took its estimate so far from the measurement that ``hrftc_step``
    recovered, which the flat step, without a recovery, does not)."""
    if step.filter.options.adaptive:
        return TRAJECTORY_START
    P0, _, _, threshold, warmup = TRAJECTORY_START
    return P0, 1e-5, 1e-5, threshold, warmup


def controller_trajectory(step: ControllerStep, run: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The step's inputs at every sample of a run (verify's): measurements ``run["y"]`` and
    references ``run["theta_ref"]``, ``run["omega_ref"]``, ``run["alpha_ref"]``, each (N, size),
    from the paper's unknown-noise start at x̂0 = y(0). The states come from the step itself,
    in one CasADi ``mapaccum``; the torques it returns are not applied (the run is given)."""
    f = step.function
    state = ca.MX.sym("state", step.size)
    nj = step.nj
    drive = ca.MX.sym("drive", 5 * nj)  # y = [θ; ω], then the three references
    refs = ca.vertsplit(drive, [0, 2 * nj, 3 * nj, 4 * nj, 5 * nj])
    advance = ca.Function("advance", [state, drive], [f(state, *refs)[0]])
    signals = np.hstack([run["y"], run["theta_ref"], run["omega_ref"], run["alpha_ref"]])
    start = step.initial_state(run["y"][0], *trajectory_start(step), "hrftc")
    states = np.asarray(advance.mapaccum(len(signals) - 1)(start, signals[:-1].T)).T
    return {"state": np.vstack([start, states]), "y": run["y"], "theta_ref": run["theta_ref"],
            "omega_ref": run["omega_ref"], "alpha_ref": run["alpha_ref"]}
