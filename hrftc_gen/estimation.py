"""UKF, AUKF, JUKF and AJUKF steps from one builder (MODEL.md §2; paper eqs. 2–11, Algorithm 1,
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

from dataclasses import dataclass, replace
from functools import cached_property

import casadi as ca
import numpy as np

from .contract import measurement_limits
from .model import A465, N_JOINTS, N_STATES

N_MEASUREMENTS = N_STATES  # y = [θ; ω] + v


@dataclass(frozen=True)
class FilterOptions:
    """Options of the sigma-point filter; the four paper variants are in :data:`VARIANTS`."""

    joint: bool = True          # augment the state with ρ (JUKF, AJUKF)
    adaptive: bool = True       # estimate Q̂, R̂ online (AUKF, AJUKF)
    alpha: float = 0.15         # sigma-point spread (paper)
    beta: float = 2.0           # prior-distribution weight (paper: Gaussian)
    kappa: float = 0.0          # secondary scaling (paper)
    forgetting: float = 0.999   # ϱ of Γk = (1 − ϱ)/(1 − ϱᵏ), for the noise of x and y
    noise_floor: float = 1e-12  # least diagonal entry of Q̂ and R̂
    jump_memories: tuple[float, ...] = (0.8, 0.95, 0.99)  # evidence windows ≈ 5, 20, 100 samples
    jump_threshold: float = 25.0  # χ²(1) level at which a loss jump is accepted (5σ)
    jump_coupling: float = 0.05   # squared signature correlation above which evidence is shared
    jump_nis_tolerance: float = 1.0  # median channel NIS above which the evidence is scaled
    jump_slack: float = 0.2       # a jump must land ρ̂j in (−slack, 1 + slack)
    jump_isolation: float = 10.0  # statistic by which a jump must beat an overlapping rival's
    pivot_floor: float = 1e-14  # relative floor on Cholesky pivots (point 5)
    gate_bound: float = 25.0    # χ²(1) level of a channel's NIS above which it is an outlier
    # Samples in a row a channel may be gated (θ, then ω channels): a loss shows first as a
    # burst of velocity innovations, which the filter must see, so ω is not gated (NaN only).
    gate_patience: tuple[int, ...] = (1000,) * N_JOINTS + (0,) * N_JOINTS
    stale_check: bool = True    # a channel repeating its last reading exactly is not delivered
    # Exploit the step's structure (only the lower triangle of each symmetric product, the
    # loss signature by three directional derivatives instead of a Jacobian, common
    # subexpressions merged); False gives the plain formulation it is verified against.
    structured: bool = True
    # The scheme by which the filter's model predicts one sample ahead (model.INTEGRATORS):
    # the central sigma point, so the predicted mean, and the noise matching's residual. The
    # plant is always RK4.
    integrator: str = "rk4"
    # The scheme for the other sigma points' offsets from the central one (the propagation
    # of P) and for the loss signature (point 8).
    covariance_integrator: str = "euler"

    @property
    def n(self) -> int:
        return N_STATES + (N_JOINTS if self.joint else 0)

    @property
    def weights(self) -> tuple[float, float, float]:
        """(W0m, W0c, Wi) of eq. (5)."""
        n, a = self.n, self.alpha
        lam = a * a * (n + self.kappa) - n
        w0m = lam / (n + lam)
        return w0m, w0m + 1 - a * a + self.beta, 1.0 / (2 * (n + lam))

    @property
    def spread(self) -> float:
        """sqrt(n + λ): how far the sigma points stand from the mean, in Cholesky columns."""
        return (self.alpha ** 2 * (self.n + self.kappa)) ** 0.5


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

    arm: A465
    options: FilterOptions
    name: str

    @property
    def n(self) -> int:
        return self.options.n

    @cached_property
    def stats_layout(self) -> tuple[tuple[str, int], ...]:
        """The parts of the filter's memory ``stats``, in order, with their sizes."""
        m, nj = N_MEASUREMENTS, N_JOINTS
        parts = [("channel_nis", m),   # recent mean of each channel's NIS (the gate's scale)
                 ("outlier_run", m),   # samples in a row each channel has been an outlier
                 ("innovation_last", m),  # each channel's innovation when it was last used
                 ("y_last", m)]        # what each channel delivered last (stale-data check)
        if self.options.adaptive:
            parts += [("y_prev", m), ("r_prev", m), ("r2_mean", m), ("r_lag_mean", m),
                      ("moment_counts", 2),  # samples averaged into r2_mean, r_lag_mean
                      ("usable", 2)]         # y_prev, r_prev came from fully used samples
            if self.options.joint:
                parts.append(("signature", N_STATES * nj))
                for w in range(len(self.options.jump_memories)):
                    parts += [(f"evidence{w}", nj), (f"information{w}", nj * nj)]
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
        a cancelling entry, an off-diagonal information term, carries its neighbours' error).
        A window's loss-jump evidence G is measured against its spread without a jump, √Jjj of
        its information, too: it is corrected by J ν, and its test is G² / Jjj."""
        stats = np.atleast_2d(np.asarray(stats, dtype=float))
        scales, where, start = np.empty_like(stats), {}, 0
        for name, size in self.stats_layout:
            block = np.abs(stats[:, start:start + size])
            scales[:, start:start + size] = np.maximum(1.0, block.max(axis=1, keepdims=True))
            where[name] = slice(start, start + size)
            start += size
        for name, evidence in where.items():
            if name.startswith("evidence"):
                window = name.removeprefix("evidence")
                diagonal = stats[:, where["information" + window]][:, ::N_JOINTS + 1]
                spread = np.sqrt(np.abs(diagonal)).max(axis=1, keepdims=True)
                scales[:, evidence] = np.maximum(scales[:, evidence], spread)
        return scales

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
            x, rho = X[:N_STATES], X[N_STATES:]
            return ca.vertcat(self.arm.plant_step_expr(x, tau, rho, integrator), rho)
        return self.arm.plant_step_expr(X, tau, ca.SX.zeros(N_JOINTS), integrator)

    @cached_property
    def function(self) -> ca.Function:
        """The step: (x̂, P, Q̂, R̂, stats, k, τ(k−1), y(k)) -> the same at k, NIS, guards,
        jumps, gated. ``y`` may hold NaN: a channel not delivered at this sample."""
        o, n, m = self.options, self.n, N_MEASUREMENTS
        x_hat, P = ca.SX.sym("x_hat", n), ca.SX.sym("P", n, n)
        Q_hat, R_hat = ca.SX.sym("Q_hat", n, n), ca.SX.sym("R_hat", m, m)
        stats = ca.SX.sym("stats", self.n_stats)
        k, tau, y = ca.SX.sym("k"), ca.SX.sym("tau", N_JOINTS), ca.SX.sym("y", m)
        memory = self.split_stats(stats)
        W0m, W0c, Wi = o.weights
        H = ca.horzcat(ca.SX.eye(m), ca.SX.zeros(m, n - m))

        # Time update (eqs. 3-5): sigma points about x̂, propagated through the model.
        # The Cholesky factor of P with the states the arm's configuration depends on first
        # (θ2, θ3), so that only 4 of the offset points move them and the rest share the
        # central point's sines, cosines and mass matrix (any square root of P gives the UT).
        order = self.sigma_order
        L, raised_P = guarded_cholesky(symmetrise(P)[order, order], o.pivot_floor)
        spread = o.spread * L[sorted(range(n), key=order.__getitem__), :]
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
        finite = ca.fabs(y) <= ca.DM(measurement_limits(N_JOINTS, N_JOINTS))  # false for NaN
        # A reading repeated exactly is stale (a stuck sensor or a frozen bus): a noisy sensor
        # never repeats itself to the last bit. Quantised sensors set stale_check = False.
        fresh = ca.logic_not(ca.logic_and(k >= 1, y == memory["y_last"])) if o.stale_check else 1
        delivered = ca.logic_and(finite, fresh)
        xi_all = ca.if_else(delivered, y - H @ x_pred, 0)
        used, gated, inflation, gate_memory = self._gate(memory, delivered, xi_all, Pyy_all)
        gate_memory = ca.vertcat(gate_memory, ca.if_else(finite, y, memory["y_last"]))
        U = ca.diag(used)
        xi = used * xi_all
        Pyy = U @ Pyy_all @ U + ca.diag(1 - used)  # a left-out channel: decoupled, ξ = 0
        Lyy, raised_yy = guarded_cholesky(Pyy, o.pivot_floor)
        K = cholesky_solve(Lyy, U @ (P_pred @ H.T).T).T  # zero columns for left-out channels
        x_new = x_pred + K @ xi
        I_KH = ca.SX.eye(n) - K @ H
        P_new = (symmetric_product(I_KH, I_KH, P_pred, structured=o.structured)
                 + symmetric_product(K, K, R_used, structured=o.structured))
        nis = ca.sumsqr(forward_substitution(Lyy, xi))

        k_new = k + 1
        jumps = ca.SX.zeros(N_JOINTS)
        stats_new = [gate_memory]
        if o.adaptive:
            Q_new, R_new, noise_memory = self._noise_update(Q_hat, R_hat, memory, used, tau, y,
                                                            x_hat)
            stats_new.append(noise_memory)
            if o.joint:
                x_new, P_new, jump_memory, jumps = self._loss_jump(
                    memory, x_hat, centre, K, Lyy, U, xi, inflation, x_new, P_new)
                stats_new.append(jump_memory)
        else:
            Q_new, R_new = Q_hat, R_hat

        outputs = [ca.densify(v) for v in (x_new, P_new, Q_new, R_new, ca.vertcat(*stats_new),
                                           k_new, nis, ca.vertcat(raised_P, raised_yy), jumps,
                                           gated)]
        return ca.Function(
            self.name, [x_hat, P, Q_hat, R_hat, stats, k, tau, y],
            ca.cse(outputs) if o.structured else outputs,
            ["x_hat", "P", "Q_hat", "R_hat", "stats", "k", "tau", "y"],
            ["x_hat_next", "P_next", "Q_hat_next", "R_hat_next", "stats_next", "k_next", "nis",
             "guards", "jumps", "gated"])

    def _unscented_moments(self, x_hat, tau, centre, spread, D):
        """x̄ − γ0 and P_γ of eqs. (4)-(5) from the sigma points' offsets D = [γ(x̂ ± Sj) − c],
        S = spread, c = ``centre`` (x̂ stepped by the spread's scheme), exploiting the rows of
        that scheme that are affine in the state (θ under Euler, ρ always): for those the
        unscented transform is exact, so their offsets are
        A Sj and their mean offset is 0, and only the rows of the nonlinear dynamics need the
        sums over sigma points. The lower triangles are formed and mirrored. In exact
        arithmetic this is the plain formulation's result.
        """
        o, n = self.options, self.n
        W0m, W0c, Wi = o.weights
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
        ``gate_bound`` times the inflation: the median over channels of their recent mean NIS,
        or of this sample's if larger (≥ 1; divided by ``jump_nis_tolerance``). A
        change of the noise inflates every channel at once and raises the median, so it is not
        gated (and the noise estimate follows it); a spike, a stuck value or an offset in one
        sensor leaves the median where it was. An outlier is left out for at most
        ``gate_patience`` samples in a row: a loss of effectiveness shows first as a burst of
        large velocity innovations, which the filter must see (the position channels' patience
        is long: a loss moves a position only by Te²/2 per sample). Returns the used channels
        (1/0), ``gated`` (0 used, 1 left out by the gate, 2 not delivered: NaN, beyond its limit
        or a stale repeat), the inflation, and the gate's channel NIS, outlier runs and
        innovations for the next sample.
        """
        o, parts = self.options, memory
        ratio = xi ** 2 / ca.diag(Pyy)
        inflation = ca.fmax(1, ca.fmax(median_value(parts["channel_nis"]), median_value(ratio))
                            / o.jump_nis_tolerance)
        excess = ca.fmax(0, ca.fabs(xi) - ca.fabs(parts["innovation_last"]))
        outlier = ca.logic_and(delivered, excess ** 2 > o.gate_bound * inflation * ca.diag(Pyy))
        run = parts["outlier_run"]
        patience = ca.DM(o.gate_patience)
        gated_out = ca.logic_and(outlier, run < patience)
        used = ca.if_else(ca.logic_and(delivered, ca.logic_not(gated_out)), 1, 0)
        gated = ca.if_else(delivered, ca.if_else(gated_out, 1, 0), 2)
        channel_nis = ca.if_else(used, 0.9 * parts["channel_nis"] + 0.1 * ratio,
                                 parts["channel_nis"])
        run_new = ca.if_else(outlier, run + 1, ca.if_else(delivered, 0, run))
        innovation_last = ca.if_else(used, xi, parts["innovation_last"])
        return used, gated, inflation, ca.vertcat(channel_nis, run_new, innovation_last)

    def _noise_update(self, Q_hat, R_hat, memory, used, tau, y, x_hat):
        """Q̂, R̂ of x and y by covariance matching on the measurements' one-step residuals.

        With every state measured, rk = yk − f(yk−1, τk−1, ρ̂k−1) ≈ wk−1 + vk − F vk−1, so per
        channel E[rk²] ≈ Q + 2R and E[rk rk−1] ≈ −R (F = I + O(Te)): both noises are identified
        from two moments of the measurements alone, exponentially weighted by Algorithm 1's
        forgetting factor Γn = (1 − ϱ)/(1 − ϱⁿ), n the samples averaged so far. No filter
        quantity enters, so no feedback can drive Q̂ → 0 while R̂ grows, which Algorithm 1's
        simultaneous Sage-Husa update does here. A residual needs two fully used samples (f
        couples the channels), and the lag moment two residuals in a row; samples with a channel
        left out are skipped, so a glitch never enters the noise estimate. Each diagonal entry
        is floored at ``noise_floor``; until both moments exist the prior Q̂, R̂ are kept. The
        losses' block of Q̂ is kept as it is: their changes are handled by :meth:`_loss_jump`.
        """
        o, parts = self.options, memory
        rho_hat = x_hat[N_STATES:] if o.joint else ca.SX.zeros(N_JOINTS)
        all_used = ca.mmin(used)  # 1 when no channel is left out
        y_prev_ok, r_prev_ok = parts["usable"][0], parts["usable"][1]
        r_ok = ca.logic_and(all_used, y_prev_ok)
        lag_ok = ca.logic_and(r_ok, r_prev_ok)
        y_safe = ca.if_else(all_used, y, parts["y_prev"])  # never let a NaN into the memory
        r = ca.if_else(r_ok, y_safe - self.arm.plant_step_expr(parts["y_prev"], tau, rho_hat,
                                                                   o.integrator), 0)
        n0, n1 = parts["moment_counts"][0] + r_ok, parts["moment_counts"][1] + lag_ok

        def average(mean, value, count, ok):
            Gamma = (1 - o.forgetting) / (1 - o.forgetting ** ca.fmax(count, 1))
            return ca.if_else(ok, (1 - Gamma) * mean + Gamma * value, mean)

        c0 = average(parts["r2_mean"], r ** 2, n0, r_ok)
        c1 = average(parts["r_lag_mean"], r * parts["r_prev"], n1, lag_ok)
        known = n1 >= 1
        R_diag = ca.if_else(known, ca.fmax(o.noise_floor, -c1), ca.diag(R_hat))
        Q_diag = ca.if_else(known, ca.fmax(o.noise_floor, c0 - 2 * R_diag),
                            ca.diag(Q_hat)[:N_STATES])
        if o.joint:
            Q_diag = ca.vertcat(Q_diag, ca.diag(Q_hat)[N_STATES:])
        memory_new = ca.vertcat(y_safe, ca.if_else(r_ok, r, parts["r_prev"]), c0, c1, n0, n1,
                                all_used, r_ok)
        return ca.diag(Q_diag), ca.diag(R_diag), memory_new

    def _loss_jump(self, memory, x_hat, centre, K, Lyy, U, xi, inflation, x_new, P_new):
        """Generalised likelihood-ratio test for a jump in ρ, and the jump when it is accepted.

        Eq. (22) models ρ as a slow random walk, which cannot follow a fault's step, and the
        paper's Sage-Husa inflation of Q̂ cannot start while the loss's gain is near zero. Instead,
        after Willsky and Jones (1976): Σ (6×3), the signature of a unit loss jump on the
        predicted state, follows the filter, Σ⁻ = A (I − Kx) Σ + B with A = ∂f/∂x, B = ∂f/∂ρ.
        Evidence G = Σ λⁱ Σ⁻ᵀ Pyy⁻¹ ξ and information J = Σ λⁱ Σ⁻ᵀ Pyy⁻¹ Σ⁻ are accumulated
        over a bank of windows (``jump_memories``; the bank stands for the unknown jump time:
        a long window dilutes a recent jump, a short one cannot see a small one). For a jump of
        actuator j alone a window gives the size νj = Gj / Jjj and the statistic Gj² / Jjj
        (χ²(1) without a jump). Per sample, the largest statistic over windows and actuators is
        accepted when it exceeds ``jump_threshold``, lands ρ̂j within ``jump_slack`` of [0, 1],
        and beats the statistic of every overlapping actuator by ``jump_isolation`` (twice the
        log-likelihood ratio of the two explanations); actuators whose signatures overlap the
        accepted one's (joints 2 and 3 share D's 2x2 block) are not tested in the same sample,
        and their evidence is cleared with the accepted one's, so a fault of joint 2 is not
        blamed on joint 3 next; a decoupled actuator (joint 1) is tested on what is left. An
        accepted jump corrects ρ̂j and x̂ (by Σ νj) and raises P's entry for ρj to 1/Jjj
        (adding a positive semidefinite term keeps P positive definite). Channels the gate left
        out (``U`` = diag(used)) add neither evidence nor information.

        A jump of the noise itself (Q̂ lags it by about a second) inflates the innovations of
        every channel, a loss mostly those of its own joint: evidence and information are
        divided by the gate's ``inflation`` (the median channel NIS when above
        ``jump_nis_tolerance``), so the statistic stays χ²-scaled while the noise estimate
        catches up, and a fault, which leaves most channels quiet, is not slowed.
        """
        o, nx, nj = self.options, N_STATES, N_JOINTS
        nw = len(o.jump_memories)
        sig = ca.reshape(memory["signature"], nx, nj)
        evidence = [memory[f"evidence{w}"] for w in range(nw)]
        info = [ca.reshape(memory[f"information{w}"], nj, nj) for w in range(nw)]
        rho = x_hat[nx:]
        # Σ⁻ = A Σ + B at this sample (Σ is stored after the update), A and B the Jacobians of
        # ``centre``, x̂ stepped by the spread's scheme, which the time update computed already.
        # Column j is its derivative along [Σj; ej]: three forward directional derivatives
        # instead of the nine columns of [A B].
        directions = ca.vertcat(sig, ca.SX.eye(nj))
        if o.structured:
            sig_pred = ca.jtimes(centre[:nx], x_hat, directions)
        else:
            sig_pred = ca.jacobian(centre[:nx], x_hat) @ directions
        Kx = K[:nx, :]
        white = forward_substitution(Lyy, U @ sig_pred)  # Lyy⁻¹ Σ⁻ on the used channels
        white_xi = forward_substitution(Lyy, xi)
        g, I = white.T @ white_xi / inflation, white.T @ white / inflation
        evidence = [lam * G + g for lam, G in zip(o.jump_memories, evidence)]
        info = [symmetrise(lam * J + I) for lam, J in zip(o.jump_memories, info)]
        overlap = [[ca.if_else(I[i, j] ** 2 > o.jump_coupling * I[i, i] * I[j, j], 1, 0)
                    for j in range(nj)] for i in range(nj)]

        accept, nu, var = ca.SX.zeros(nj), ca.SX.zeros(nj), ca.SX.zeros(nj)
        for _ in range(nj):
            blocked = [ca.fmin(1, sum(accept[j] * overlap[i][j] for j in range(nj)))
                       for i in range(nj)]
            stat = [[ca.if_else(blocked[j], 0, G[j] ** 2 / (J[j, j] + 1e-300)) for j in range(nj)]
                    for G, J in zip(evidence, info)]
            best = stat[0][0]
            for row in stat:
                for value in row:
                    best = ca.fmax(best, value)
            found = ca.SX(0)  # one acceptance per pass: the first (window, actuator) at the best
            accepted = ca.SX.zeros(nj)  # this pass's jump (one actuator at most)
            for w in range(nw):
                for j in range(nj):
                    size = evidence[w][j] / (info[w][j, j] + 1e-300)
                    target = rho[j] + size  # a loss lies in [0, 1]: a jump must land near it
                    plausible = ca.logic_and(target > -o.jump_slack, target < 1 + o.jump_slack)
                    # Isolated: no overlapping actuator explains the evidence nearly as well.
                    rival = ca.SX(0)
                    for i in range(nj):
                        if i != j:
                            rival = ca.fmax(rival, overlap[i][j] * stat[w][i])
                    isolated = stat[w][j] - rival >= o.jump_isolation
                    decisive = ca.logic_and(stat[w][j] >= best, stat[w][j] > o.jump_threshold)
                    pick = ca.if_else(ca.logic_and(ca.logic_and(decisive, isolated),
                                                   ca.logic_and(found == 0, plausible)), 1, 0)
                    found = found + pick
                    e_j = ca.SX.zeros(nj)
                    e_j[j] = pick
                    accept = accept + e_j
                    accepted = accepted + e_j * size
                    var = var + e_j / (info[w][j, j] + 1e-300)
            # What this pass's jump explains is no longer evidence for the others, in every
            # window (no decision of the pass depends on it: the pass accepts one at most).
            evidence = [G - Jw @ accepted for G, Jw in zip(evidence, info)]
            nu = nu + accepted

        coupled = ca.vertcat(*[ca.fmin(1, sum(accept[j] * overlap[i][j] for j in range(nj)))
                               for i in range(nj)])
        keep = 1 - ca.fmax(accept, coupled)
        evidence = [keep * G for G in evidence]
        info = [J * (keep @ keep.T) for J in info]
        sig_new = (ca.SX.eye(nx) - Kx) @ sig_pred    # Σ after this sample's update
        jump = accept * nu
        x_new = x_new + ca.vertcat(sig_new @ jump, jump)
        P_new = P_new + ca.diag(ca.vertcat(ca.SX.zeros(nx), accept * ca.fmax(0, var - ca.diag(P_new)[nx:])))
        packed = [ca.vec(sig_new)] + [ca.vertcat(G, ca.vec(J)) for G, J in zip(evidence, info)]
        return x_new, P_new, ca.vertcat(*packed), accept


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
    drive = ca.SX.sym("drive", N_JOINTS + N_MEASUREMENTS)
    args = [ca.reshape(p, *f.size_in(i)) for i, p in enumerate(parts)]
    out = f(*args, drive[:N_JOINTS], drive[N_JOINTS:])
    advance = ca.Function("advance", [packed, drive],
                          [ca.vertcat(*[ca.vec(o) for o in out[:6]])]).mapaccum(len(y) - 1)
    x0 = np.zeros(n)
    x0[:N_STATES] = y[0]
    start = np.concatenate([x0, (P0 * np.eye(n)).ravel(), (Q0 * np.eye(n)).ravel(),
                            (R0 * np.eye(N_MEASUREMENTS)).ravel(), np.zeros(step.n_stats), [0.0]])
    states = np.asarray(advance(start, np.hstack([tau[:-1], y[1:]]).T)).T  # after steps 1..N
    before = np.vstack([start, states[:-1]])                               # inputs of steps 1..N
    offsets = np.cumsum([0] + sizes)
    names = f.name_in()[:6]
    signals = {name: before[:, offsets[i]:offsets[i + 1]] for i, name in enumerate(names)}
    signals["tau"], signals["y"] = tau[:-1], y[1:]
    return signals


def filter_step(arm: A465, variant: str, options: FilterOptions | None = None) -> FilterStep:
    """The step of ``variant`` (ukf, aukf, jukf, ajukf); ``options`` override the paper's."""
    base = VARIANTS[variant]
    if options is not None:
        base = replace(options, joint=base.joint, adaptive=base.adaptive)
    return FilterStep(arm, base, f"{variant}_step")
