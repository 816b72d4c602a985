"""UKF, AUKF, JUKF and AJUKF steps from one builder (docs/estimation.md; paper eqs. 2–11, Algorithm 1,
eqs. 22–24).

Two switches select the variant: ``joint`` augments the state with the losses ρ as a random
walk (eq. 22: X = [x; ρ], n = 9), ``adaptive`` estimates the noise covariances online with the
forgetting factor Γk = (1 − ϱ)/(1 − ϱᵏ) of Algorithm 1. The measurement is y = [θ; ω] + v.

How the covariances stay symmetric positive definite (the printed algorithm does not):

1. *Predicted covariance about the central sigma point.* With α = 0.15, n = 9 the central
   weights are W0m ≈ −43, W0c ≈ −40 and Σ Wc (γi − x̄)(γi − x̄)ᵀ can be indefinite. With
   di = γi − γ0 and m = x̄ − γ0 = Σi≥1 Wi di that sum equals, exactly,
   ``Σi≥1 Wi di diᵀ + (β − α²) m mᵀ``, a sum of positive semidefinite terms whenever β ≥ α²
   (paper: β = 2). The filter uses this form; it is the textbook UT, reordered.
2. *Linear measurement.* y = Hx + v with H = [I 0], so ŷ = H x̄, Pyy = H P⁻ Hᵀ + R̂ and
   Pxy = P⁻ Hᵀ exactly (the UT of a linear map; no second sigma-point set), and the update is
   the Joseph form ``P = (I − KH) P⁻ (I − KH)ᵀ + K R̂ Kᵀ``, positive definite for any gain.
   The gain K = Pxy Pyy⁻¹ comes from a Cholesky solve.
3. *Noise estimates that cannot go indefinite.* Algorithm 1's Sage-Husa updates subtract, and
   run together they drift (here: Q̂ → 1e-8, R̂ → 5e-4 with both truths 1e-5). Every state is
   measured, so both noises are identified from the measurements alone: per channel the one-step
   model residual r = y(k) − f(y(k−1), τ, ρ̂) has E[r²] ≈ Q + 2R and E[r(k) r(k−1)] ≈ −R. The two
   moments are averaged with Algorithm 1's forgetting factor Γk; Q̂, R̂ are diagonal, each entry
   floored at ``noise_floor`` (see :meth:`FilterStep._noise_update`).
4. *No estimate from one sample.* Γ1 = 1 would set R̂ from a single sample; the prior Q̂, R̂ are
   kept until both moments exist.
5. *Guarded Cholesky.* Each Cholesky pivot below ``pivot_floor`` times the matrix's largest
   |diagonal entry| is raised to it, and the step's ``guards`` output counts the pivots raised
   (P's, then Pyy's), so a guard is never silent. Every covariance is symmetrised as it is formed.

6. *Sensor glitches.* A channel that was not delivered (NaN, beyond its limit, or a stale
   exact repeat of its last reading) or whose innovation jumped beyond its last used one by
   more than ``gate_bound`` in normalised innovation squared (scaled like the jump test's
   evidence when every channel's innovations are inflated at once: a noise change is not a
   glitch) is left out of the update, the noise moments and the loss-jump evidence; ``gated``
   reports it (:meth:`FilterStep._gate`).

7. *Structure.* Only the lower triangle of each symmetric product (Σ Wi di diᵀ, the Joseph
   form, K R̂ Kᵀ) is formed and mirrored, the loss signature Σ⁻ = A Σ + B is three forward
   directional derivatives of the centre (x̂ stepped by ``covariance_integrator``) instead of
   the Jacobian [A B], and CasADi's ``cse`` merges
   the sigma points' shared subexpressions: 9.6k operations for the AJUKF instead of 15.5k.
   ``structured = False`` gives the plain formulation it is tested equal to.

8. *Two schemes for the model.* The one-step predictions, the central sigma point (hence the
   predicted mean) and the noise matching's residual, step by ``integrator`` (RK4); the other
   points' offsets from the centre and the loss signature by ``covariance_integrator``
   (Euler): they only shape P and the jump test's statistic, where Euler's O(Te) relative
   error is far below the noise, while an Euler prediction is off by Te²/2 ω̇ a sample, which
   the jump test reads as losses at high speed and the noise matching as noise
   (docs/estimation.md).
   P is factored with the configuration angles first, so most points share the centre's
   trigonometry and mass matrix.

The AJUKF follows a fault's step in ρ with a likelihood-ratio test for a jump of the losses
(:meth:`FilterStep._loss_jump`); ``docs/estimation.md`` gives the reasons and the numbers.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field, replace
from functools import cached_property

import casadi as ca
import numpy as np
from scipy.stats import chi2

from .contract import measurement_limits
from .model import INTEGRATORS, N_JOINTS, SerialArm


def measured_channels(y):
    """1 for each channel of y = [θ; ω] the sensor delivered: within its limit (false for NaN,
    ±Inf and anything beyond, which is not a reading)."""
    joints = y.numel() // 2
    return ca.fabs(y) <= ca.DM(measurement_limits(joints, joints))


def _option(default, low: float | None = None, high: float | None = None, *,
            low_open: bool = False, size: tuple[int, int] | None = None,
            choices: tuple[str, ...] | None = None):
    """A filter option a generator config may set, with what it accepts (``config`` reads
    these): a number in [low, high] (or (low, high]), a list of ``size`` of them, a flag or
    one of ``choices``."""
    return field(default=default, metadata={"low": low, "high": high, "low_open": low_open,
                                            "size": size, "choices": choices})


@dataclass(frozen=True)
class FilterOptions:
    """Options of the sigma-point filter; the four paper variants are in :data:`VARIANTS`."""

    joint: bool = True          # augment the state with ρ (JUKF, AJUKF)
    adaptive: bool = True       # estimate Q̂, R̂ online (AUKF, AJUKF)
    alpha: float = _option(0.15, 0.0, 1.0, low_open=True)  # sigma-point spread (paper)
    beta: float = _option(2.0, 0.0, 100.0)   # prior-distribution weight (paper: Gaussian; ≥ α²)
    kappa: float = _option(0.0, 0.0, 100.0)  # secondary scaling (paper)
    # ϱ of Γk = (1 − ϱ)/(1 − ϱᵏ), for the noise of x and y
    forgetting: float = _option(0.999, 0.0, 0.99999, low_open=True)
    noise_floor: float = _option(1e-12, 0.0, 1.0, low_open=True)  # least entry of Q̂ and R̂
    # μ of the residuals' running sum that resolves Q̂ from R̂
    noise_sum_memory: float = _option(0.95, 0.0, 0.999)
    # clip of a sample's squared running sum, in the moment's units
    noise_sum_clip: float = _option(4.0, 1.0, 1e9)
    # least Q̂ / R̂ and R̂ / Q̂: what the moments tell from 0
    noise_resolution: float = _option(0.01, 0.0, 1.0)
    # samples the moments go on from after a change of the noise
    noise_restart: float = _option(50.0, 1.0, 1e9)
    # samples the moments need before they replace the prior
    noise_min_count: float = _option(50.0, 1.0, 1e9)
    # samples from the start before the losses are estimated
    settle_samples: float = _option(100.0, 0.0, 1e9)
    # ν* of the CUSUMs that open the loss-jump test's windows
    jump_drifts: tuple[float, ...] = _option((0.05,), 1e-3, 1.0, size=(1, 4))
    jump_threshold: float = _option(25.0, 1.0, 1e6)  # χ²(1) level at which a jump is accepted
    jump_pair: float = _option(25.0, 0.0, 1e6)       # χ²(1) by which two overlapping jumps beat one
    # samples in a row a jump must be proposed before it is made
    jump_confirm: float = _option(2.0, 1.0, 1000.0)
    # level at which a window's drift left unexplained is not white
    jump_drift_p: float = _option(1e-3, 0.0, 1.0, low_open=True)
    # share of a hypothesis's statistic its drift test allows beyond chance
    jump_mismatch: float = _option(0.3, 0.0, 10.0)
    # What tells a window's jump from a change of the noise: "drift", the angles' and the
    # block's velocities' summed innovations less their part along the signature (at
    # jump_drift_p, with jump_mismatch), or "angles", the angles' summed innovations alone, at
    # jump_angle_p (a loss does not move them; a change of the noise does)
    jump_witness: str = _option("drift", choices=("drift", "angles"))
    # level at which a window's summed angle innovations are not white ("angles")
    jump_angle_p: float = _option(0.2, 0.0, 0.999, low_open=True)
    witness_fast: float = _option(0.7, 0.0, 0.9999)   # memory of the angles' fast NIS average
    witness_slow: float = _option(0.98, 0.0, 0.9999)  # ... and of the slow one, the noise scale
    witness_bound: float = _option(3.0, 1.0, 1e6)   # fast / slow above which the test holds off
    witness_limit: float = _option(2.0, 1.0, 1e6)   # ... and the slow average above which it does
    witness_lag: float = _option(0.3, 0.0, 1.0)     # ... and the angles' lag-one correlation
    witness_release: float = _option(20.0, 0.0, 1e9)  # quiet samples before the test resumes
    # The angles' lag-one correlation beyond ±witness_lag restarts the noise moments too: the
    # innovations of a filter whose Q̂ lags a fall of the noise alternate (it over-corrects),
    # those of one whose R̂ is too large drift, and the moments' long memory would take
    # seconds to follow.
    witness_lag_restarts: bool = _option(True)
    # the residual is ρ̂ less this many standard deviations
    residual_sigmas: float = _option(3.0, 0.0, 100.0)
    # median angle-channel NIS above which the gate's bound is scaled
    gate_nis_tolerance: float = _option(1.0, 1.0, 1e6)
    jump_slack: float = _option(0.2, 0.0, 10.0)  # ρ̂ is kept in (−slack, 1 + slack)
    jump_margin: float = _option(0.1, 0.0, 10.0)  # a jump lands ρ̂ within it of [0, 1]
    # statistic by which a jump must beat an overlapping rival's
    jump_isolation: float = _option(10.0, 0.0, 1e6)
    # A jump's losses get this many times the variance 1/J its window gives them: J is what
    # the noise estimates say the window holds, and they lag a change of the noise, so the
    # residual clears the threshold once the samples after the jump bear it out
    jump_variance: float = _option(1.0, 1.0, 1e6)
    pivot_floor: float = _option(1e-14, 0.0, 1e-3, low_open=True)  # relative Cholesky floor
    gate_bound: float = _option(25.0, 1.0, 1e9)  # χ²(1) of a channel's NIS beyond which an outlier
    # Samples in a row a channel may be gated (θ, then ω channels): a loss shows first as a
    # burst of velocity innovations, which the filter must see, so ω is not gated (NaN only).
    # (The default is the A465's; GeneratorConfig sizes it to its arm: default_gate_patience.)
    gate_patience: tuple[int, ...] = _option((1000,) * N_JOINTS + (0,) * N_JOINTS, 0, 10 ** 9,
                                             size=(2 * N_JOINTS, 2 * N_JOINTS))
    # Samples a channel may be dark (not delivered) and still be tested as a spike when it
    # comes back; after longer it is re-admitted: the estimate drifted meanwhile (and P grew
    # with it), so its first readings are large innovations, not glitches.
    gate_dark: int = _option(20, 1, 10 ** 9)
    # a channel repeating its last reading exactly is not delivered
    stale_check: bool = _option(True)
    # Exploit the step's structure (only the lower triangle of each symmetric product, the
    # loss signature by three directional derivatives instead of a Jacobian, common
    # subexpressions merged); False gives the plain formulation it is verified against.
    structured: bool = True
    # The scheme by which the filter's model predicts one sample ahead (model.INTEGRATORS):
    # the central sigma point, so the predicted mean, and the noise matching's residual. The
    # plant is always RK4.
    integrator: str = _option("rk4", choices=tuple(INTEGRATORS))
    # The scheme for the other sigma points' offsets from the central one (the propagation
    # of P) and for the loss signature (point 8).
    covariance_integrator: str = _option("euler", choices=tuple(INTEGRATORS))
    # How the loss signature is propagated (point 8): "derivative", by the model's directional
    # derivatives (A Σ + B exactly, at x̂); "sigma", by the sigma points' offsets, the
    # statistical linearisation the time update makes anyway (A S from their central
    # differences, S the spread), which skips differentiating the dynamics; "auto", the arm's
    # cheaper one (SerialArm.signature_scheme).
    signature_scheme: str = _option("auto", choices=("auto", "derivative", "sigma"))
    # How ρ̂ is kept within ``jump_slack`` of [0, 1]: "clip", each loss estimate clipped
    # alone; "project", the whole estimate moved to its conditional mean given the losses on
    # the bounds they crossed (FilterStep._project_losses); "auto", the arm's
    # (SerialArm.loss_bounds).
    loss_bounds: str = _option("auto", choices=("auto", "clip", "project"))

    @staticmethod
    def default_gate_patience(joints: int) -> tuple[int, ...]:
        """``gate_patience``'s default for an arm of ``joints``: 1000 for the angles, 0 for
        the velocities."""
        return (1000,) * joints + (0,) * joints

    def size(self, joints: int) -> int:
        """The filter's state size on an arm of ``joints``: [θ; ω] (and ρ for a joint
        filter)."""
        return 2 * joints + (joints if self.joint else 0)

    def weights(self, n: int) -> tuple[float, float, float]:
        """(W0m, W0c, Wi) of eq. (5) for a state of size n."""
        a = self.alpha
        lam = a * a * (n + self.kappa) - n
        w0m = lam / (n + lam)
        return w0m, w0m + 1 - a * a + self.beta, 1.0 / (2 * (n + lam))

    def spread(self, n: int) -> float:
        """sqrt(n + λ): how far the sigma points stand from the mean, in Cholesky columns."""
        return (self.alpha ** 2 * (n + self.kappa)) ** 0.5


VARIANTS: dict[str, FilterOptions] = {
    "ukf": FilterOptions(joint=False, adaptive=False),
    "aukf": FilterOptions(joint=False, adaptive=True),
    "jukf": FilterOptions(joint=True, adaptive=False),
    "ajukf": FilterOptions(joint=True, adaptive=True),
}


def symmetrise(M: ca.SX) -> ca.SX:
    return 0.5 * (M + M.T)


def symmetric_product(A: ca.SX, B: ca.SX, S: ca.SX | None = None, *,
                      structured: bool = True) -> ca.SX:
    """The symmetric A S Bᵀ (S = I when None) of a product known to be symmetric (A = B, or a
    Joseph form); ``structured`` forms its lower triangle only and mirrors it, else it is the
    full product symmetrised."""
    left = A if S is None else A @ S
    if not structured:
        return symmetrise(left @ B.T)
    n = A.shape[0]
    M = ca.SX.zeros(n, n)
    for i in range(n):
        for j in range(i + 1):
            M[i, j] = ca.dot(left[i, :].T, B[j, :].T)
            if i != j:
                M[j, i] = M[i, j]
    return M


def guarded_cholesky(M: ca.SX, pivot_floor: float) -> tuple[ca.SX, ca.SX]:
    """Lower L with L Lᵀ = M; pivots below ``pivot_floor``·max |diag(M)| are raised to it.

    Returns (L, number of pivots raised).
    """
    n = M.shape[0]
    floor = pivot_floor * ca.fmax(ca.mmax(ca.fabs(ca.diag(M))), 1e-300)  # > 0 whatever M is
    L = ca.SX.zeros(n, n)
    raised = ca.SX(0)
    for j in range(n):
        pivot = M[j, j] - ca.sumsqr(L[j, :j]) if j else M[j, j]
        raised += ca.if_else(pivot < floor, 1, 0)
        L[j, j] = ca.sqrt(ca.fmax(pivot, floor))
        for i in range(j + 1, n):
            dot = ca.dot(L[i, :j], L[j, :j]) if j else 0
            L[i, j] = (M[i, j] - dot) / L[j, j]
    return L, raised


def sorted_values(v: ca.SX) -> list[ca.SX]:
    """The entries of ``v`` in increasing order (odd-even transposition network of fmin/fmax)."""
    items = [v[i] for i in range(v.numel())]
    for round_ in range(len(items)):
        for i in range(round_ % 2, len(items) - 1, 2):
            items[i], items[i + 1] = ca.fmin(items[i], items[i + 1]), ca.fmax(items[i], items[i + 1])
    return items


def median_value(v: ca.SX) -> ca.SX:
    ordered = sorted_values(v)
    middle = len(ordered) // 2
    return ordered[middle] if len(ordered) % 2 else 0.5 * (ordered[middle - 1] + ordered[middle])


def forward_substitution(L: ca.SX, B: ca.SX) -> ca.SX:
    """X with L X = B for lower-triangular L (written out: a symbolic solve would be dense QR)."""
    n = L.shape[0]
    rows = []
    for i in range(n):
        acc = B[i, :]
        for j in range(i):
            acc = acc - L[i, j] * rows[j]
        rows.append(acc / L[i, i])
    return ca.vertcat(*rows)


def cholesky_solve(L: ca.SX, B: ca.SX) -> ca.SX:
    """X with (L Lᵀ) X = B, by a forward and a backward substitution."""
    Z = forward_substitution(L, B)
    n = L.shape[0]
    rows = [None] * n
    for i in reversed(range(n)):
        acc = Z[i, :]
        for j in range(i + 1, n):
            acc = acc - L[j, i] * rows[j]
        rows[i] = acc / L[i, i]
    return ca.vertcat(*rows)


@dataclass(frozen=True)
class FilterStep:
    """The filter step of one variant of ``arm``; ``function`` is its CasADi Function."""

    arm: SerialArm
    options: FilterOptions
    name: str

    @property
    def nj(self) -> int:
        """The arm's joints (actuators, losses)."""
        return self.arm.n

    @property
    def nx(self) -> int:
        """The arm's states [θ; ω], the measured channels too: y = [θ; ω] + v."""
        return 2 * self.arm.n

    @property
    def n(self) -> int:
        return self.options.size(self.arm.n)

    @property
    def weights(self) -> tuple[float, float, float]:
        return self.options.weights(self.n)

    @property
    def spread(self) -> float:
        return self.options.spread(self.n)

    @cached_property
    def stats_layout(self) -> tuple[tuple[str, int], ...]:
        """The parts of the filter's memory ``stats``, in order, with their sizes."""
        m, nj = self.nx, self.nj
        parts = [("channel_nis", m),   # recent mean of each channel's NIS (the gate's scale)
                 ("outlier_run", m),   # samples in a row each channel has been an outlier
                 ("innovation_last", m),  # each channel's innovation when it was last used
                 ("y_last", m)]        # what each channel delivered last (stale-data check)
        if self.options.adaptive:
            parts += [("witness", 4),  # the angle channels' NIS (fast, slow), lag correlation,
                                       # samples the loss-jump test still holds off
                      ("witness_last", nj),  # their normalised innovations at the last sample
                      ("y_prev", m), ("r_prev", m), ("r_lag_mean", m),
                      ("r_sum", m), ("r_sum2_mean", m),  # the residuals' running sum, its power
                      ("moment_counts", 2),  # samples averaged into r_sum2_mean, r_lag_mean
                      ("usable", 2)]         # y_prev, r_prev came from fully used samples
            if self.options.joint:
                m, start = self.window_starts[-1]
                parts += [("signature", self.nx * nj),
                          # the loss-jump test's windows, block by block (window_starts)
                          ("windows", start + self.window_size(m)),
                          ("pending", nj)]  # samples in a row each jump has been proposed
        return tuple(parts)

    @property
    def n_stats(self) -> int:
        """Size of the filter's memory: the gate's, the noise moments', the loss-jump test's."""
        return sum(size for _, size in self.stats_layout)

    def split_stats(self, stats) -> dict:
        out, start = {}, 0
        for name, size in self.stats_layout:
            out[name] = stats[start:start + size]
            start += size
        return out

    def memory_scales(self, stats: np.ndarray) -> np.ndarray:
        """The magnitude each entry of the memory ``stats`` (one sample per row) is compared
        at in single precision (``verify``): per field of :attr:`stats_layout`, its largest
        |value|, at least 1 (float rounds an entry relative to what it was computed from, and
        a cancelling entry, an off-diagonal information term, carries its neighbours' error);
        each loss-jump window's parts (:meth:`window_parts`) on their own. A window's evidence
        G is measured against its spread without a jump, √Jjj of its information, too: its
        test is G² / Jjj."""
        stats = np.atleast_2d(np.asarray(stats, dtype=float))
        scales, start = np.empty_like(stats), 0

        def scale(part: slice) -> None:
            block = np.abs(stats[:, part])
            scales[:, part] = np.maximum(1.0, block.max(axis=1, keepdims=True))

        for name, size in self.stats_layout:
            if name != "windows":
                scale(slice(start, start + size))
                start += size
                continue
            for m, offset in self.window_starts:  # each window's parts on their own
                parts = self.window_slices(m, start + offset)
                for part in parts.values():
                    scale(part)
                spread = np.sqrt(np.abs(stats[:, parts["J"]][:, ::m + 1])).max(axis=1)
                scales[:, parts["G"]] = np.maximum(scales[:, parts["G"]], spread[:, None])
            start += size
        return scales

    def _resolved(self, option: str) -> str:
        """An option that may leave the choice to the arm, resolved: "auto" is the arm's
        attribute of the same name."""
        value = getattr(self.options, option)
        return getattr(self.arm, option) if value == "auto" else value

    @property
    def signature_scheme(self) -> str:
        """``signature_scheme`` resolved: "auto" is the arm's cheaper scheme."""
        return self._resolved("signature_scheme")

    @property
    def loss_bounds(self) -> str:
        """``loss_bounds`` resolved: "auto" is the arm's."""
        return self._resolved("loss_bounds")

    @cached_property
    def sigma_order(self) -> list[int]:
        """The states in the order P is factored: the arm's configuration angles first."""
        first = list(self.arm.configuration_joints)
        return first + [i for i in range(self.n) if i not in first]

    def transition(self, X: ca.SX, tau: ca.SX, integrator: str | None = None) -> ca.SX:
        """One sample of the filter's model: the plant with ρ held, ρ a random walk (eq. 23),
        by ``integrator`` (default: the options')."""
        integrator = integrator or self.options.integrator
        if self.options.joint:
            x, rho = X[:self.nx], X[self.nx:]
            return ca.vertcat(self.arm.plant_step_expr(x, tau, rho, integrator), rho)
        return self.arm.plant_step_expr(X, tau, ca.SX.zeros(self.nj), integrator)

    @cached_property
    def function(self) -> ca.Function:
        """The step: (x̂, P, Q̂, R̂, stats, k, τ(k−1), y(k)) -> the same at k, NIS, guards,
        jumps, gated. ``y`` may hold NaN: a channel not delivered at this sample."""
        o, n, m, nx = self.options, self.n, self.nx, self.nx
        x_hat, P = ca.SX.sym("x_hat", n), ca.SX.sym("P", n, n)
        Q_hat, R_hat = ca.SX.sym("Q_hat", n, n), ca.SX.sym("R_hat", m, m)
        stats = ca.SX.sym("stats", self.n_stats)
        k, tau, y = ca.SX.sym("k"), ca.SX.sym("tau", self.nj), ca.SX.sym("y", m)
        memory = self.split_stats(stats)
        W0m, W0c, Wi = self.weights
        H = ca.horzcat(ca.SX.eye(m), ca.SX.zeros(m, n - m))

        # Time update (eqs. 3-5): sigma points about x̂, propagated through the model.
        # The Cholesky factor of P with the states the arm's configuration depends on first
        # (θ2, θ3), so that only 4 of the offset points move them and the rest share the
        # central point's sines, cosines and mass matrix (any square root of P gives the UT).
        order = self.sigma_order
        L, raised_P = guarded_cholesky(symmetrise(P)[order, order], o.pivot_floor)
        spread = self.spread * L[sorted(range(n), key=order.__getitem__), :]
        gamma0 = self.transition(x_hat, tau)
        # The offsets di = γi − γ0 by the spread's scheme, about its own central point (the
        # same γ0 when the schemes are one).
        centre = gamma0 if o.covariance_integrator == o.integrator else self.transition(
            x_hat, tau, o.covariance_integrator)
        D = ca.horzcat(*[self.transition(x_hat + s * spread[:, j], tau, o.covariance_integrator)
                         - centre for s in (1, -1) for j in range(n)])
        if o.structured:
            mean_offset, P_gamma = self._unscented_moments(x_hat, tau, centre, spread, D)
        else:
            mean_offset = Wi * ca.sum2(D)                     # x̄ − γ0 (W0m multiplies d0 = 0)
            P_gamma = (Wi * symmetric_product(D, D, structured=False)
                       + (W0c - W0m - 1) * symmetric_product(mean_offset, mean_offset,
                                                             structured=False))
        x_pred = gamma0 + mean_offset
        # The adaptive variants' noise estimates are diagonal (one variance per channel, point
        # 3): only the diagonals of the Q̂, R̂ handed in are read, and the products with them
        # skip the zeros. The fixed Q, R of the UKF and JUKF are whatever the user gives.
        if o.adaptive:
            Q_used, R_used = ca.diag(ca.diag(Q_hat)), ca.diag(ca.diag(R_hat))
        else:
            Q_used, R_used = symmetrise(Q_hat), symmetrise(R_hat)
        P_pred = P_gamma + Q_used

        # Measurement update (eqs. 8-11) on the channels the gate lets through: linear
        # measurement, Cholesky gain, Joseph form.
        Pyy_all = P_pred[:m, :m] + R_used  # H P⁻ Hᵀ + R̂
        finite = measured_channels(y)
        # A reading repeated exactly is stale (a stuck sensor or a frozen bus): a noisy sensor
        # never repeats itself to the last bit. Quantised sensors set stale_check = False.
        fresh = ca.logic_not(ca.logic_and(k >= 1, y == memory["y_last"])) if o.stale_check else 1
        delivered = ca.logic_and(finite, fresh)
        xi_all = ca.if_else(delivered, y - H @ x_pred, 0)
        used, gated, gate_memory = self._gate(memory, delivered, xi_all, Pyy_all)
        gate_memory = ca.vertcat(gate_memory, ca.if_else(finite, y, memory["y_last"]))
        U = ca.diag(used)
        xi = used * xi_all
        Pyy = U @ Pyy_all @ U + ca.diag(1 - used)  # a left-out channel: decoupled, ξ = 0
        Lyy, raised_yy = guarded_cholesky(Pyy, o.pivot_floor)
        K = cholesky_solve(Lyy, U @ (P_pred @ H.T).T).T  # zero columns for left-out channels
        if o.joint:
            # While the states settle from their start, their errors are not a loss: the losses
            # keep their prior (zero gain rows; the Joseph form holds for any gain).
            settled = k >= o.settle_samples
            K = ca.vertcat(K[:nx, :], settled * K[nx:, :])
        x_new = x_pred + K @ xi
        I_KH = ca.SX.eye(n) - K @ H
        P_new = (symmetric_product(I_KH, I_KH, P_pred, structured=o.structured)
                 + symmetric_product(K, K, R_used, structured=o.structured))
        nis = ca.sumsqr(forward_substitution(Lyy, xi))

        k_new = k + 1
        jumps = ca.SX.zeros(self.nj)
        scale = ca.SX(1)  # how far the innovations exceed what the filter expects (≥ 1)
        stats_new = [gate_memory]
        if o.adaptive:
            witness = self._witness(memory, used, xi, Pyy)
            Q_new, R_new, noise_memory = self._noise_update(Q_hat, R_hat, memory, used, tau, y,
                                                            x_hat, witness)
            stats_new += [witness["memory"], noise_memory]
            if o.joint:
                x_new, P_new, jump_memory, jumps = self._loss_jump(
                    memory, x_hat, centre, (D, L), K, Pyy, U, xi, witness, k, x_new, P_new)
                stats_new.append(jump_memory)
                scale = witness["scale"]
        else:
            Q_new, R_new = Q_hat, R_hat
        if o.joint:
            # A loss lies in [0, 1]: the estimate is kept within ``jump_slack`` of it (while the
            # filter converges from P0, the losses' wide prior takes up the states' errors).
            if self.loss_bounds == "project":
                x_new = self._project_losses(x_new, P_new)
            rho_kept = ca.fmin(ca.fmax(x_new[nx:], -o.jump_slack), 1 + o.jump_slack)
            x_new = ca.vertcat(x_new[:nx], rho_kept)
        # The detector's residual: the loss's lower confidence bound, ρ̂ less
        # ``residual_sigmas`` standard deviations (P's, widened by the noise scale).
        residual = (x_new[nx:] - o.residual_sigmas * ca.sqrt(
            ca.fmax(0, ca.diag(P_new)[nx:]) * scale) if o.joint else ca.SX.zeros(self.nj))

        outputs = [ca.densify(v) for v in (x_new, P_new, Q_new, R_new, ca.vertcat(*stats_new),
                                           k_new, nis, ca.vertcat(raised_P, raised_yy), jumps,
                                           gated, residual)]
        return ca.Function(
            self.name, [x_hat, P, Q_hat, R_hat, stats, k, tau, y],
            ca.cse(outputs) if o.structured else outputs,
            ["x_hat", "P", "Q_hat", "R_hat", "stats", "k", "tau", "y"],
            ["x_hat_next", "P_next", "Q_hat_next", "R_hat_next", "stats_next", "k_next", "nis",
             "guards", "jumps", "gated", "residual"])

    def _project_losses(self, x_new, P_new):
        """The estimate conditioned on each loss it pushed out of (−slack, 1 + slack) lying on
        the bound it crossed: the estimate projection of D. Simon's survey "Kalman filtering
        with state constraints" (2010), so that a loss whose wide prior took up the states'
        errors takes its correlated states and losses along instead of leaving them fitted to
        a value the clip threw away. Loss by loss, each on the covariance already conditioned
        on the ones before it (so the joint conditional mean: a loss set on its bound stays
        there); only P's loss columns are conditioned, and P itself is kept. A loss whose
        variance the earlier ones have all but explained (below 1e-9 of its own) is left to
        the clip."""
        o, nx = self.options, self.nx
        columns = P_new[:, nx:]          # P's loss columns, conditioned as the losses are set
        for j in range(self.nj):
            value = x_new[nx + j]
            excess = value - ca.fmin(ca.fmax(value, -o.jump_slack), 1 + o.jump_slack)
            pivot = columns[nx + j, j]
            active = ca.logic_and(excess != 0, pivot > 1e-9 * P_new[nx + j, nx + j])
            gain = ca.if_else(active, 1 / pivot, 0)
            x_new = x_new - columns[:, j] * (gain * excess)
            columns = columns - columns[:, j] @ (gain * columns[nx + j, :])
        return x_new

    def _unscented_moments(self, x_hat, tau, centre, spread, D):
        """x̄ − γ0 and P_γ of eqs. (4)-(5) from the sigma points' offsets D = [γ(x̂ ± Sj) − c],
        S = spread, c = ``centre`` (x̂ stepped by the spread's scheme), exploiting the rows of
        that scheme that are affine in the state (θ under Euler, ρ always): for those the
        unscented transform is exact, so their offsets are
        A Sj and their mean offset is 0, and only the rows of the nonlinear dynamics need the
        sums over sigma points. The lower triangles are formed and mirrored. In exact
        arithmetic this is the plain formulation's result.
        """
        n = self.n
        W0m, W0c, Wi = self.weights
        jacobian = ca.jacobian(centre, x_hat)
        affine = [i for i in range(n)
                  if not ca.depends_on(jacobian[i, :], ca.vertcat(x_hat, tau))]
        curved = [i for i in range(n) if i not in affine]
        A = ca.evalf(jacobian[affine, :]) if affine else ca.DM(0, n)
        AS = A @ spread                                  # offsets of the affine rows, + side
        plus, minus = D[curved, :n], D[curved, n:]
        mean_curved = Wi * ca.sum2(D[curved, :])
        # Each block of P_γ by rows (affine / curved) and columns: Wi Σ di djᵀ over the 2n
        # points, the affine offsets being ±A Sj.
        blocks = {("a", "a"): 2 * Wi * symmetric_product(AS, AS),
                  ("c", "a"): Wi * (plus - minus) @ AS.T,
                  ("c", "c"): (Wi * (symmetric_product(plus, plus) + symmetric_product(minus, minus))
                               + (W0c - W0m - 1) * symmetric_product(mean_curved, mean_curved))}
        index = {i: ("a", affine.index(i)) if i in affine else ("c", curved.index(i))
                 for i in range(n)}
        P_gamma = ca.SX.zeros(n, n)
        for i in range(n):
            for j in range(i + 1):
                (bi, ri), (bj, rj) = index[i], index[j]
                if (bi, bj) == ("a", "c"):
                    value = blocks[("c", "a")][rj, ri]
                else:
                    value = blocks[(bi, bj)][ri, rj]
                P_gamma[i, j] = value
                P_gamma[j, i] = value
        mean_offset = ca.SX.zeros(n)
        for row, i in enumerate(curved):
            mean_offset[i] = mean_curved[row]
        return mean_offset, P_gamma

    def _gate(self, memory, delivered, xi, Pyy):
        """Which channels the update uses: the innovation consistency gate.

        A glitch makes the innovation jump; a filter that drifts from the arm makes it grow
        over many samples, and must not be cut off from the channel that would correct it. So
        what is tested is the innovation beyond the one of the channel's last used sample: a
        delivered channel is an outlier when (|ξi| − |ξi,last|)², normalised by Pyy,ii, exceeds
        ``gate_bound`` times the inflation: the median over the angle channels of their recent
        mean NIS, or of this sample's if larger (≥ 1; divided by ``gate_nis_tolerance``). A
        change of the noise inflates every channel at once and raises the median, so it is not
        gated (and the noise estimate follows it); a spike, a stuck value or an offset in one
        sensor leaves the median where it was. An outlier is left out for at most
        ``gate_patience`` samples in a row: a loss of effectiveness shows first as a burst of
        large velocity innovations, which the filter must see (the position channels' patience
        is long: a loss moves a position only by Te²/2 per sample). A channel that was dark
        for ``gate_dark`` samples or more is used unexamined on its return (re-acquisition: the
        estimate drifted while it was dark and P grew with it). Returns the used channels
        (1/0), ``gated`` (0 used, 1 left out by the gate, 2 not delivered: NaN, beyond its limit
        or a stale repeat), and the gate's channel NIS, outlier runs and innovations for the
        next sample.
        """
        o, parts = self.options, memory
        ratio = xi ** 2 / ca.diag(Pyy)
        witness = slice(0, self.nj)  # the angle channels: a loss does not reach them at first
        inflation = ca.fmax(1, ca.fmax(median_value(parts["channel_nis"][witness]),
                                       median_value(ratio[witness])) / o.gate_nis_tolerance)
        excess = ca.fmax(0, ca.fabs(xi) - ca.fabs(parts["innovation_last"]))
        # The run counts outliers in a row, or dark samples as a negative number: a channel
        # dark for gate_dark samples or more is re-admitted unexamined when it comes back.
        run = parts["outlier_run"]
        back = run <= -o.gate_dark
        outlier = ca.logic_and(ca.logic_and(delivered, ca.logic_not(back)),
                               excess ** 2 > o.gate_bound * inflation * ca.diag(Pyy))
        patience = ca.DM(o.gate_patience)
        gated_out = ca.logic_and(outlier, run < patience)
        used = ca.if_else(ca.logic_and(delivered, ca.logic_not(gated_out)), 1, 0)
        gated = ca.if_else(delivered, ca.if_else(gated_out, 1, 0), 2)
        channel_nis = ca.if_else(used, 0.9 * parts["channel_nis"] + 0.1 * ratio,
                                 parts["channel_nis"])
        dark = ca.fmax(-o.gate_dark, ca.fmin(run, 0) - 1)
        run_new = ca.if_else(outlier, ca.fmax(run, 0) + 1, ca.if_else(delivered, 0, dark))
        innovation_last = ca.if_else(used, xi, parts["innovation_last"])
        return used, gated, ca.vertcat(channel_nis, run_new, innovation_last)

    def _noise_update(self, Q_hat, R_hat, memory, used, tau, y, x_hat, witness):
        """Q̂, R̂ of x and y by covariance matching on the measurements' one-step residuals.

        With every state measured, rk = yk − f(yk−1, τk−1, ρ̂k−1) ≈ wk−1 + vk − F vk−1, so per
        channel E[rk rk−1] ≈ −R (F = I + O(Te)): R̂ is that moment. Q is read from the running
        sum s = μ s + r (μ = ``noise_sum_memory``), E[s²] = Q / (1 − μ²) + 2R / (1 + μ): over
        about 1 / (1 − μ) samples the process noise adds up where the measurement noise
        cancels, so Q is resolved beside an R thousands of times larger (r² alone gives Q + 2R,
        which cannot). The moments are exponentially weighted by Algorithm 1's forgetting
        factor Γn = (1 − ϱ)/(1 − ϱⁿ), n the samples averaged so far; no filter quantity enters,
        so no feedback can drive Q̂ → 0 while R̂ grows, which Algorithm 1's simultaneous
        Sage-Husa update does here. A residual needs two fully used samples (f couples the
        channels), and the lag moment two residuals in a row; samples with a channel left out
        are skipped, so a glitch never enters the noise estimate. Each entry is floored at
        ``noise_floor`` and at ``noise_resolution`` times the other noise; the prior Q̂, R̂ are
        kept for the first ``noise_min_count`` samples. When the witnesses see the noise change
        (``changed``), the moments go on as if ``noise_restart`` samples old. The losses' block
        of Q̂ is kept as it is: their changes are handled by :meth:`_loss_jump`.
        """
        o, parts = self.options, memory
        rho_hat = x_hat[self.nx:] if o.joint else ca.SX.zeros(self.nj)
        all_used = ca.mmin(used)  # 1 when no channel is left out
        y_prev_ok, r_prev_ok = parts["usable"][0], parts["usable"][1]
        r_ok = ca.logic_and(all_used, y_prev_ok)
        lag_ok = ca.logic_and(r_ok, r_prev_ok)
        y_safe = ca.if_else(all_used, y, parts["y_prev"])  # never let a NaN into the memory
        r = ca.if_else(r_ok, y_safe - self.arm.plant_step_expr(parts["y_prev"], tau, rho_hat,
                                                                   o.integrator), 0)
        # A change of the noise the witnesses saw: the moments go on from a short memory, so
        # the estimates catch up within a few tens of samples.
        counts = ca.if_else(witness["changed"], ca.fmin(parts["moment_counts"], o.noise_restart),
                            parts["moment_counts"])
        n0, n1 = counts[0] + r_ok, counts[1] + lag_ok

        def average(mean, value, count, ok):
            Gamma = (1 - o.forgetting) / (1 - o.forgetting ** ca.fmax(count, 1))
            return ca.if_else(ok, (1 - Gamma) * mean + Gamma * value, mean)

        c1 = average(parts["r_lag_mean"], r * parts["r_prev"], n1, lag_ok)
        mu = o.noise_sum_memory
        r_sum = ca.if_else(r_ok, mu * parts["r_sum"] + r, parts["r_sum"])
        # The running sum also sums any bias of the residual, a loss not yet diagnosed above
        # all, and would read it as process noise within tens of samples: each sample's s² is
        # clipped at ``noise_sum_clip`` times the moment, a winsorised mean, divided by what
        # the clip leaves of a Gaussian s²'s mean, E[min(χ²₁, c)] = P(χ²₃ < c) + c P(χ²₁ > c),
        # so that it stays unbiased on noise. A rise of the noise itself the angle channels
        # show, and the clip rises with their fast NIS average: it is followed as fast.
        clip = o.noise_sum_clip
        kept = float(chi2.cdf(clip, 3) + clip * chi2.sf(clip, 1))
        bound = clip * ca.fmax(1, witness["fast"]) * parts["r_sum2_mean"]
        s2 = ca.if_else(counts[0] >= o.noise_min_count, ca.fmin(r_sum ** 2, bound) / kept,
                        r_sum ** 2)
        cs = average(parts["r_sum2_mean"], s2, n0, r_ok)
        known = n1 >= o.noise_min_count  # until then the prior Q̂, R̂
        R_lag = ca.fmax(o.noise_floor, -c1)
        # E[s²] = Q / (1 − μ²) + 2 R / (1 + μ) for s = μ s + r: the sums weigh Q against R
        # over about 1 / (1 − μ) samples, where the one-step moments see R alone.
        Q_sum = ca.fmax(o.noise_floor, (cs - 2 * R_lag / (1 + mu)) * (1 - mu * mu))
        # Neither estimate goes below what a second of residuals can tell from zero beside
        # the other: a variance estimated at 0 makes the filter trust what it cannot.
        R_diag = ca.if_else(known, ca.fmax(R_lag, o.noise_resolution * Q_sum), ca.diag(R_hat))
        Q_diag = ca.if_else(known, ca.fmax(Q_sum, o.noise_resolution * R_diag),
                            ca.diag(Q_hat)[:self.nx])
        if o.joint:
            Q_diag = ca.vertcat(Q_diag, ca.diag(Q_hat)[self.nx:])
        memory_new = ca.vertcat(y_safe, ca.if_else(r_ok, r, parts["r_prev"]), c1, r_sum, cs,
                                n0, n1, all_used, r_ok)
        return ca.diag(Q_diag), ca.diag(R_diag), memory_new

    def _witness(self, memory, used, xi, Pyy) -> dict:
        """The angle channels as witnesses of the noise: their normalised innovations squared,
        averaged over the channels this sample and then fast and slowly over samples. A loss
        moves an angle only by Te²/2 ω̇ a sample, so they see the noise and not the losses.
        The slow average is the noise ``scale`` (the innovations' variance over what the filter
        expects, at least 1); the fast one ``witness_bound`` times above it is a change of the
        noise (or the filter's start) that the estimates have not caught up with: ``hold``."""
        o, a = self.options, slice(0, self.nj)
        used_angles = used[a]
        count = ca.sum1(used_angles)
        fast_prev, slow_prev, lag_prev = (memory["witness"][i] for i in range(3))
        z = used_angles * xi[a] / ca.sqrt(ca.diag(Pyy)[a])  # normalised angle innovations
        z_prev = memory["witness_last"]
        seen = ca.sumsqr(z) / ca.fmax(1, count)
        sample = ca.if_else(count > 0, seen, slow_prev)
        fast = o.witness_fast * fast_prev + (1 - o.witness_fast) * sample
        slow = o.witness_slow * slow_prev + (1 - o.witness_slow) * sample
        # A filter whose noise estimates lag the noise is not always too confident (an R̂ too
        # large hides a Q̂ too small), but its innovations are no longer white: their lag-one
        # correlation is the second witness.
        both = used_angles * (z_prev != 0)
        lag_sample = ca.if_else(ca.sum1(both) > 0,
                                ca.sum1(both * z * z_prev) / ca.fmax(1, ca.sum1(both)), lag_prev)
        lag = o.witness_slow * lag_prev + (1 - o.witness_slow) * lag_sample
        jumped = fast > o.witness_bound * ca.fmax(1, slow_prev)
        alert = ca.logic_or(ca.logic_or(jumped, slow > o.witness_limit), lag > o.witness_lag)
        # The hold lasts until the witnesses have been quiet for ``witness_release`` samples.
        left = ca.if_else(alert, o.witness_release, ca.fmax(0, memory["witness"][3] - 1))
        changed = (ca.logic_or(jumped, ca.fabs(lag) > o.witness_lag) if o.witness_lag_restarts
                   else jumped)
        return {"hold": left > 0, "changed": changed, "scale": ca.fmax(1, slow), "fast": fast,
                "z": z,
                "memory": ca.vertcat(fast, slow, lag, left, ca.if_else(used_angles, z, 0))}

    def _loss_jump(self, memory, x_hat, centre, offsets, K, Pyy, U, xi, witness, k, x_new,
                   P_new):
        """Generalised likelihood-ratio test for a jump in ρ, and the jump when it is accepted.

        Eq. (22) models ρ as a slow random walk, which cannot follow a fault's step, and the
        paper's Sage-Husa inflation of Q̂ cannot start while the loss's gain is near zero. Instead,
        after Willsky and Jones (1976): Σ (6×3), the signature of a unit loss jump on the
        predicted state, follows the filter, Σ⁻ = A (I − Kx) Σ + B with A = ∂f/∂x, B = ∂f/∂ρ.
        Each sample adds evidence g = Σωᵀ Pωω⁻¹ ξω and information I = Σωᵀ Pωω⁻¹ Σω from the
        velocity channels (on the angles a loss's signature is buried in their own process
        noise, and they witness the noise instead: :meth:`_witness`), divided by the noise
        scale the angle channels show. The actuators fall into blocks whose velocities D(θ)
        couples (:attr:`actuator_blocks`: joint 1, and joints 2 and 3 of the A465): a block's
        losses show only in its own velocities, so each block is tested on its channels alone.

        *When.* A jump of actuator j at sample θ is best judged on the evidence since θ, G = Σ g
        and J = Σ I; a window longer than the time since the jump dilutes it, a shorter one
        wastes it, and a bank of exponentially fading windows is at best 41 % as efficient as the
        window that starts at the jump. So each actuator and sign keeps a CUSUM (Page, 1954) of
        the log-likelihood ratio of a jump of ``jump_drifts``, S = max(0, S + ν* gj − ν*² Ijj /
        2), whose last return to zero estimates when a jump began, and sums its block's G and J
        since then (a CUSUM of a small ν* rises for every larger jump of its sign). Σ is the
        signature of a jump long ago; n samples after a jump the innovations have seen the part
        1 − (1 − k)ⁿ of it (k the velocity gain), so a window weighs its n-th sample by that part.

        *Which.* Per window, every set A of the block's actuators that may have jumped together
        (at most two): sizes νA = JAA⁻¹ GA, statistic eA = GAᵀ νA (χ²(|A|) without a jump),
        scored eA − ``jump_pair`` (|A| − 1), each further jump earning its place. The window's
        answer is its best set, when it beats by ``jump_isolation`` every set of no more
        actuators that is not part of it (overlapping signatures are not told apart on less),
        lands every loss within ``jump_margin`` of [0, 1], and leaves a white drift: over the
        window the angles' and the block's velocities' innovations are summed too, D = Σ c z,
        with the signature's direction S = Σ c W; a loss drifts the velocities along S and
        nothing else, a noise the filter underestimates drifts every channel, so |D|² less the
        part along S must be χ²(3 + m − |A|) within ``jump_drift_p`` and a share
        ``jump_mismatch`` of eA (the fresh-jump signature is an approximation: a loss leaves a
        trace of its size). With ``jump_witness = "angles"`` the angles alone witness the
        window, without the allowance: a loss does not move them, a change of the noise moves
        them as much as the velocities, so their sums must be χ²(n) within ``jump_angle_p``
        (the same test for every set of the window, and the velocities' sums are not kept).

        *Decided.* A block's best answer above ``jump_threshold`` is proposed; it is made when it
        has been proposed ``jump_confirm`` samples in a row (a single sample cannot tell a loss
        from the onset of a noise change) and no witness holds the test off. A jump corrects ρ̂
        and the block's velocities (by the part of Σ ν shown since the window began; the
        angles, which a few samples of it move by Te Σ Δω, are left to the filter), raises P's
        entries for the losses to their variance, ``jump_variance``/J (a positive semidefinite
        term keeps P positive definite), and restarts the block's windows. Channels the gate
        left out (``U`` = diag(used)) add neither evidence nor information.
        """
        o, nx, nj = self.options, self.nx, self.nj
        sig = ca.reshape(memory["signature"], nx, nj)
        rho = x_hat[nx:]
        # Σ⁻ = A Σ + B at this sample (Σ is stored after the update), A and B the Jacobians of
        # ``centre``, x̂ stepped by the spread's scheme, which the time update computed already.
        # Column j is its derivative along [Σj; ej]: three forward directional derivatives
        # instead of the nine columns of [A B]. Or, by the sigma points (``offsets``: their
        # offsets D from the centre and P's reordered Cholesky factor L), [A B] v ≈ (A S) S⁻¹ v
        # with A S = (D₊ − D₋) / 2 and S = spread · L's rows in the state's order.
        directions = ca.vertcat(sig, ca.SX.eye(nj))
        if self.signature_scheme == "sigma":
            D, L = offsets
            AS = 0.5 * (D[:nx, :self.n] - D[:nx, self.n:])
            sig_pred = AS @ (forward_substitution(L, directions[self.sigma_order, :])
                             / self.spread)
        elif o.structured:
            sig_pred = ca.jtimes(centre[:nx], x_hat, directions)
        else:
            sig_pred = ca.jacobian(centre[:nx], x_hat) @ directions
        Kx = K[:nx, :]
        hold = ca.logic_or(witness["hold"], k < o.settle_samples)
        weight = ca.if_else(hold, 0, 1 / witness["scale"])  # a held sample adds nothing
        root = ca.sqrt(weight)
        z_angles = root * witness["z"]
        w = slice(nj, nx)  # the velocity channels
        gain = ca.sum1(ca.diag(Kx[w, w])) / nj
        used_sig = U @ sig_pred
        pending = memory["pending"]  # samples in a row each jump has been proposed
        windows = memory["windows"]
        new_windows, proposed = [], ca.SX.zeros(nj)
        accept, nu, var, shown = (ca.SX.zeros(nj) for _ in range(4))
        offset = 0
        for block in self.actuator_blocks:
            m = len(block)
            rows = [nj + i for i in block]  # the block's velocity channels
            L_b, _ = guarded_cholesky(Pyy[rows, rows], o.pivot_floor)
            W = root * forward_substitution(L_b, used_sig[rows, list(block)])
            z = root * forward_substitution(L_b, xi[rows])
            g, I = W.T @ z, symmetrise(W.T @ W)
            # A window opened by actuator j's CUSUM tests every single jump and the pairs with j
            # (the pairs without j have their own actuators' windows): every set of a block of
            # two, 2m − 1 of the m(m + 1)/2 in a larger one.
            singles = [(i,) for i in range(m)]
            answers, restarted = [], []
            for j in range(m):
                sets = singles + [A for A in itertools.combinations(range(m), 2) if j in A]
                for drift in (sign * d for d in o.jump_drifts for sign in (1.0, -1.0)):
                    memo = {name: windows[at]
                            for name, at in self.window_slices(m, offset).items()}
                    offset += self.window_size(m)
                    restart = ca.logic_or(memo["level"] <= 0, hold)  # a hold restarts them all
                    unseen = ca.if_else(restart, 1, memo["unseen"]) * (1 - gain)
                    part = 1 - unseen
                    level = ca.if_else(hold, 0, ca.fmax(0, memo["level"] + part * drift * g[j]
                                                        - 0.5 * (part * drift) ** 2 * I[j, j]))
                    # What the sample adds to the window's sums (window_parts after the two
                    # the CUSUM keeps), a restarted window holding it alone.
                    added = {"G": part * g, "J": part * part * ca.vec(I), "angles": part * z_angles,
                             "velocities": part * z, "S": part * ca.vec(W),
                             "weight": part * part * (1 - hold)}
                    added = {name: added[name] for name, _ in self.window_parts(m)[2:]}
                    summed = {name: value + ca.if_else(restart, 0, memo[name])
                              for name, value in added.items()}
                    # J is symmetric: its lower triangle's sums, mirrored
                    J = ca.reshape(summed["J"], m, m)
                    summed["J"] = ca.vec(ca.vertcat(*[ca.horzcat(*[
                        J[max(r, c), min(r, c)] for c in range(m)]) for r in range(m)]))
                    kept = {"level": level, "unseen": unseen, **summed}
                    restarted.append(ca.vertcat(*[kept[name] for name, _ in self.window_parts(m)]))
                    answers.append(self._window_answer(summed, m, sets, block, rho) + (part,))
            # The block's answer: its best acceptable window's, once above the threshold.
            top = ca.SX(-1e300)
            for score, ok, *_ in answers:
                top = ca.fmax(top, ca.if_else(ok, score, -1e300))
            found = ca.SX(0)
            block_accept = ca.SX(0)
            for score, ok, jumps, variances, part in answers:
                pick = ca.if_else(ca.logic_and(ca.logic_and(ok, score >= top),
                                               ca.logic_and(score > o.jump_threshold,
                                                            found == 0)), 1 - hold, 0)
                found = found + pick
                moved = ca.vertcat(*[jumps[i] != 0 for i in range(nj)])
                confirmed = pick
                for i in block:
                    confirmed = confirmed * ca.if_else(moved[i],
                                                       pending[i] >= o.jump_confirm - 1, 1)
                proposed = ca.fmax(proposed, pick * moved)
                accept = ca.fmax(accept, confirmed * moved)
                block_accept = ca.fmax(block_accept, confirmed)
                nu, var = nu + confirmed * jumps, var + confirmed * variances
                shown = shown + confirmed * part * jumps
            # After a jump the block's windows start afresh: the corrected estimate explains
            # their past. A CUSUM level of 0 restarts its window at the next sample, which then
            # replaces the sums instead of adding to them.
            new_windows += [ca.vertcat((1 - block_accept) * memo[0], memo[1:])
                            for memo in restarted]
        sig_new = (ca.SX.eye(nx) - Kx) @ sig_pred    # Σ after this sample's update
        jump = accept * nu
        x_new = x_new + ca.vertcat(ca.SX.zeros(nj), sig_new[w, :] @ shown, jump)
        var = o.jump_variance * var  # (CasADi folds a factor of 1: the C is as without it)
        P_new = P_new + ca.diag(ca.vertcat(ca.SX.zeros(nx),
                                           accept * ca.fmax(0, var - ca.diag(P_new)[nx:])))
        packed = [ca.vec(sig_new), *new_windows, proposed * (1 - accept) * (pending + 1)]
        return x_new, P_new, ca.vertcat(*packed), accept

    def _window_answer(self, sums, m, sets, block, rho):
        """A window's best set of jumps of the block (see :meth:`_loss_jump`) from its sums (by
        :meth:`window_parts` name): (score, acceptable, jumps and variances over all
        actuators)."""
        o, nj = self.options, self.nj
        G, J = sums["G"], ca.reshape(sums["J"], m, m)
        witnessed = self._window_witness(sums, m)
        fits = {}
        for A in sets:
            idx = list(A)
            if len(idx) == 1:
                i = idx[0]
                sizes = G[i] / (J[i, i] + 1e-300)
                explained = G[i] * sizes
                variances = [1 / (J[i, i] + 1e-300)]
                sizes = [sizes]
            else:
                a, b = idx
                det = J[a, a] * J[b, b] - J[a, b] ** 2 + 1e-300
                sizes = [(J[b, b] * G[a] - J[a, b] * G[b]) / det,
                         (J[a, a] * G[b] - J[a, b] * G[a]) / det]
                explained = G[a] * sizes[0] + G[b] * sizes[1]
                variances = [J[b, b] / det, J[a, a] / det]
            jumps, variance = ca.SX.zeros(nj), ca.SX.zeros(nj)
            for row, i in enumerate(idx):
                jumps[block[i]], variance[block[i]] = sizes[row], variances[row]
            fits[A] = (explained - o.jump_pair * (len(A) - 1), witnessed(idx, explained), jumps,
                       variance)
        best = ca.SX(-1e300)
        for score, *_ in fits.values():
            best = ca.fmax(best, score)
        found = ca.SX(0)  # the first set at the best score
        answer = (ca.SX(0), ca.SX(0), ca.SX.zeros(nj), ca.SX.zeros(nj))
        for A, (score, quiet, jumps, variance) in fits.items():
            distinct = ca.SX(1)
            for B, (other, *_) in fits.items():
                if B != A and len(B) <= len(A) and not set(B) <= set(A):
                    distinct = distinct * (score - other >= o.jump_isolation)
            pick = ca.logic_and(score >= best, found == 0)
            found = found + pick
            ok = distinct * quiet * self._plausible(rho + jumps)
            # one set is picked: its values summed in (what is not picked adds 0, and the
            # zeros of a set's jumps add nothing at all)
            answer = tuple(old + ca.if_else(pick, new, 0) for new, old in
                           zip((score, ok, jumps, variance), answer))
        return answer

    def _window_witness(self, sums, m):
        """What tells a window's jump of the actuators ``idx`` (explaining ``explained`` of its
        statistic) from a change of the noise (``jump_witness``; see :meth:`_loss_jump`): a
        function (idx, explained) -> 1 when the window's other channels stay white."""
        o, nj = self.options, self.nj
        angles, weight = sums["angles"], sums["weight"]
        if o.jump_witness == "angles":  # the same test for every set of the window
            white = ca.sumsqr(angles) <= weight * chi2.isf(o.jump_angle_p, nj)
            return lambda idx, explained: white
        z_sum, S = sums["velocities"], ca.reshape(sums["S"], m, m)
        drift_total = ca.sumsqr(angles) + ca.sumsqr(z_sum)

        def quiet(idx, explained):
            if len(idx) == 1:  # the velocities' drift along the signature, |D·S|² / |S|²
                i = idx[0]
                along = ca.dot(S[:, i], z_sum) ** 2 / (ca.sumsqr(S[:, i]) + 1e-300)
            else:
                M = S[:, idx].T @ S[:, idx]
                c = S[:, idx].T @ z_sum
                det_M = M[0, 0] * M[1, 1] - M[0, 1] ** 2 + 1e-300
                along = (M[1, 1] * c[0] ** 2 - 2 * M[0, 1] * c[0] * c[1]
                         + M[0, 0] * c[1] ** 2) / det_M
            white = weight * chi2.isf(o.jump_drift_p, nj + m - len(idx))
            return drift_total - along <= white + o.jump_mismatch * explained

        return quiet

    @cached_property
    def actuator_blocks(self) -> tuple[tuple[int, ...], ...]:
        """The actuators whose velocities the mass matrix couples, as blocks (the connected
        components of D(θ)'s structural nonzeros): a loss shows only in its block's
        velocities. The A465: (0,), (1, 2)."""
        theta = ca.SX.sym("theta", self.nj)
        D = self.arm.mass_matrix(theta)
        blocks, seen = [], set()
        for start in range(self.nj):
            if start in seen:
                continue
            block, todo = set(), [start]
            while todo:
                i = todo.pop()
                if i in block:
                    continue
                block.add(i)
                todo += [j for j in range(self.nj)
                         if not (D[i, j].is_zero() and D[j, i].is_zero())]
            seen |= block
            blocks.append(tuple(sorted(block)))
        return tuple(blocks)

    @cached_property
    def window_starts(self) -> tuple[tuple[int, int], ...]:
        """(block size m, offset in the ``windows`` memory) of each loss-jump window, in the
        order the test keeps them: block by block, actuator by actuator, each drift and
        sign."""
        out, offset = [], 0
        for block in self.actuator_blocks:
            for _ in range(2 * len(self.options.jump_drifts) * len(block)):
                out.append((len(block), offset))
                offset += self.window_size(len(block))
        return tuple(out)

    def window_parts(self, m: int) -> tuple[tuple[str, int], ...]:
        """The memory of one loss-jump window of a block of m actuators, in order: the CUSUM
        level, the part of its jump not yet shown, G, J, the angles' sums, the velocities'
        and the signature's direction S (the drift test's: ``jump_witness = "drift"``), and
        Σ c²."""
        drift = (("velocities", m), ("S", m * m)) if self.options.jump_witness == "drift" else ()
        return (("level", 1), ("unseen", 1), ("G", m), ("J", m * m), ("angles", self.nj),
                *drift, ("weight", 1))

    def window_size(self, m: int) -> int:
        return sum(size for _, size in self.window_parts(m))

    def window_slices(self, m: int, start: int = 0) -> dict[str, slice]:
        """Where each of :meth:`window_parts` lies in a memory whose window begins at
        ``start``."""
        out = {}
        for name, size in self.window_parts(m):
            out[name] = slice(start, start + size)
            start += size
        return out

    def _plausible(self, target: ca.SX) -> ca.SX:
        """1 when every loss of ``target`` lies within ``jump_margin`` of [0, 1]."""
        slack = self.options.jump_margin
        inside = [ca.logic_and(target[j] > -slack, target[j] < 1 + slack)
                  for j in range(target.numel())]
        out = inside[0]
        for item in inside[1:]:
            out = ca.logic_and(out, item)
        return out


def filter_trajectory(step: FilterStep, tau: np.ndarray, y: np.ndarray, *, P0: float = 10.0,
                      Q0: float = 1e-10, R0: float = 0.01) -> dict[str, np.ndarray]:
    """The filter's inputs at every sample of a run on measurements ``y`` (N+1, 6) under
    torques ``tau`` (N+1, 3), started from x̂0 = [y0; 0], P0, Q0, R0 (the paper's unknown-noise
    start). Evaluated symbolically in one CasADi ``mapaccum``; arrays of shape (N, size), the
    row k−1 holding the inputs of step k."""
    f, n = step.function, step.n
    sizes = [f.numel_in(i) for i in range(6)]
    packed = ca.SX.sym("state", sum(sizes))
    parts = ca.vertsplit(packed, np.cumsum([0] + sizes).tolist())
    nj, nx = step.nj, step.nx
    drive = ca.SX.sym("drive", nj + nx)
    args = [ca.reshape(p, *f.size_in(i)) for i, p in enumerate(parts)]
    out = f(*args, drive[:nj], drive[nj:])
    advance = ca.Function("advance", [packed, drive],
                          [ca.vertcat(*[ca.vec(o) for o in out[:6]])]).mapaccum(len(y) - 1)
    x0 = np.zeros(n)
    x0[:nx] = y[0]
    start = np.concatenate([x0, (P0 * np.eye(n)).ravel(), (Q0 * np.eye(n)).ravel(),
                            (R0 * np.eye(nx)).ravel(), np.zeros(step.n_stats), [0.0]])
    states = np.asarray(advance(start, np.hstack([tau[:-1], y[1:]]).T)).T  # after steps 1..N
    before = np.vstack([start, states[:-1]])                               # inputs of steps 1..N
    offsets = np.cumsum([0] + sizes)
    names = f.name_in()[:6]
    signals = {name: before[:, offsets[i]:offsets[i + 1]] for i, name in enumerate(names)}
    signals["tau"], signals["y"] = tau[:-1], y[1:]
    return signals


def filter_step(arm: SerialArm, variant: str, options: FilterOptions | None = None) -> FilterStep:
    """The step of ``variant`` (ukf, aukf, jukf, ajukf); ``options`` override the paper's."""
    base = VARIANTS[variant]
    if options is not None:
        base = replace(options, joint=base.joint, adaptive=base.adaptive)
    return FilterStep(arm, base, f"{variant}_step")
