"""The sigma-point filters: exact on a linear plant, consistent with known noise, and their
covariances positive definite whatever they are handed."""

import casadi as ca
import numpy as np
import pytest
from scipy.stats import chi2

from hrftc_gen.symbolic.estimation import VARIANTS, FilterOptions, FilterStep, filter_step
from hrftc_gen.symbolic.model import N_STATES, SerialArm


class LinearArm:
    """x(k+1) = A x(k) + B (1 − ρ) τ: the UKF must then be the Kalman filter."""

    configuration_joints = ()  # no angle is special to a linear plant
    n = 3

    def __init__(self, seed=0):
        rng = np.random.default_rng(seed)
        self.A = np.eye(6) + 0.01 * rng.normal(size=(6, 6))
        self.B = 0.01 * rng.normal(size=(6, 3))

    def plant_step_expr(self, x, tau, rho, integrator="rk4"):  # a linear map: no scheme
        return ca.DM(self.A) @ x + ca.DM(self.B) @ ((1 - rho) * tau)


def _spd(rng, n, scale):
    M = rng.normal(size=(n, n)) * scale
    return M @ M.T + scale ** 2 * np.eye(n)


def _call(step, x_hat, P, Q, R, tau, y, stats=None, k=0.0):
    stats = np.zeros(step.n_stats) if stats is None else stats
    out = step.function(x_hat, P, Q, R, stats, k, tau, y)
    return [np.asarray(o) for o in out]


def test_ukf_on_a_linear_plant_is_the_kalman_filter():
    arm = LinearArm()
    step = FilterStep(arm, VARIANTS["ukf"], "linear_ukf")
    rng = np.random.default_rng(1)
    for _ in range(20):
        x_hat, tau, y = rng.normal(size=6), rng.normal(size=3), rng.normal(size=6)
        P, Q, R = _spd(rng, 6, 0.3), _spd(rng, 6, 0.05), _spd(rng, 6, 0.1)
        x_ukf, P_ukf = _call(step, x_hat, P, Q, R, tau, y)[:2]
        # The Kalman filter, textbook form.
        x_pred = arm.A @ x_hat + arm.B @ tau
        P_pred = arm.A @ P @ arm.A.T + Q
        K = P_pred @ np.linalg.inv(P_pred + R)
        x_kf = x_pred + K @ (y - x_pred)
        P_kf = (np.eye(6) - K) @ P_pred
        np.testing.assert_allclose(x_ukf.ravel(), x_kf, rtol=0, atol=1e-10)
        np.testing.assert_allclose(P_ukf, P_kf, rtol=0, atol=1e-10 * np.abs(P_kf).max())


def test_paper_weights_make_a_negative_centre_and_the_covariance_stays_pd(arm):
    step = filter_step(arm, "ajukf")
    W0m, W0c, Wi = step.weights
    assert W0m < -40 and W0c < -40 and Wi > 0  # α = 0.15, n = 9: the printed algorithm's trap
    rng = np.random.default_rng(2)
    for _ in range(30):
        x_hat = np.concatenate([rng.uniform(-3, 3, 3), rng.uniform(-5, 5, 3), rng.uniform(0, 0.9, 3)])
        P, Q, R = _spd(rng, 9, 0.5), _spd(rng, 9, 3e-3), _spd(rng, 6, 3e-3)
        stats = rng.uniform(-1e-5, 1e-5, step.n_stats)
        out = _call(step, x_hat, P, Q, R, rng.uniform(-20, 20, 3), rng.uniform(-3, 3, 6),
                    stats, k=float(rng.integers(0, 5000)))
        for M in out[1:4]:
            assert np.all(np.isfinite(M))
            np.testing.assert_allclose(M, M.T, rtol=0, atol=1e-12 * np.abs(M).max())
            assert np.linalg.eigvalsh(M).min() > 0
        assert np.all(out[7] == 0)  # no guard needed for positive definite inputs


def test_guard_fires_and_is_reported_on_an_indefinite_covariance(arm):
    step = filter_step(arm, "aukf")
    bad_P = -np.eye(6)
    out = _call(step, np.zeros(6), bad_P, 1e-5 * np.eye(6), 1e-5 * np.eye(6), np.zeros(3),
                np.zeros(6))
    assert out[7][0] == 6  # every pivot of chol(P) raised, and counted
    assert all(np.all(np.isfinite(o)) for o in out)


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_every_variant_has_the_same_signature(arm, variant):
    f = filter_step(arm, variant).function
    assert f.name_in() == ["x_hat", "P", "Q_hat", "R_hat", "stats", "k", "tau", "y"]
    assert f.name_out()[:6] == ["x_hat_next", "P_next", "Q_hat_next", "R_hat_next",
                                "stats_next", "k_next"]
    assert f.size_in(0)[0] == (9 if VARIANTS[variant].joint else N_STATES)


def test_nees_and_nis_inside_chi_square_bounds_with_known_noise(c_engine, default_config):
    from dataclasses import replace

    from hrftc_gen.run.scenario import FilterStart, load_scenario
    from hrftc_gen.run.sim import open_loop_chunks

    base = load_scenario("paper-unknown-noise")
    start = FilterStart(x0=base.x0, P0=1e-4, Q0=1e-5, R0=1e-5)  # the truth, told to the filter
    runs, n, m = 12, 6, 6
    nees, nis = [], []
    for seed in range(runs):
        scenario = replace(base, duration=3.0, filter=start, seed=seed)
        (run,) = open_loop_chunks(c_engine, default_config, scenario, "ukf", chunk=None)
        truth, est = run.truth, run.estimates
        e = est.x_hat - truth.x
        nees.append(np.einsum("ki,kij,kj->k", e, np.linalg.inv(est.P), e))
        nis.append(est.nis)
    keep = slice(500, None)  # after the start-up transient
    nees, nis = np.array(nees)[:, keep].mean(axis=0), np.array(nis)[:, keep].mean(axis=0)
    for values, dof in ((nees, n), (nis, m)):
        low, high = chi2.ppf([0.025, 0.975], runs * dof) / runs
        inside = np.mean((values >= low) & (values <= high))
        assert inside >= 0.9, (inside, values.mean())
        assert abs(values.mean() - dof) < 0.1 * dof


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_structured_step_equals_the_plain_formulation(default_config, arm, variant):
    """Each structural shortcut (lower triangles of the symmetric products, the loss signature
    by directional derivatives, merged subexpressions) computes the plain formulation's
    numbers: on verify's random inputs and along its closed-loop trajectory, every output
    within 1e-12 of the plain one, relative to that output's largest entry (normwise). The
    NIS ξᵀ Pyy⁻¹ ξ is a quadratic form in an inverse: the last-bit differences of Pyy's entries
    (one product against the mean of two) reach it multiplied by Pyy's condition number, and
    it is held to 1e-11 (measured worst 1.3e-12)."""
    from dataclasses import replace

    from hrftc_gen.emit.registry import registry
    from hrftc_gen.emit.verify import evaluate_symbolic, reference_trajectory, sample_inputs

    entry = next(e for e in registry(default_config) if e.name == f"{variant}_step")
    plain = filter_step(arm, variant, replace(default_config.filter, structured=False))
    assert entry.function.n_instructions() < plain.function.n_instructions()
    inputs = sample_inputs(entry, np.random.default_rng(3), 300, reference_trajectory(arm, 1.0))
    for name, fast, slow in zip(entry.function.name_out(), evaluate_symbolic(entry.function, inputs),
                                evaluate_symbolic(plain.function, inputs)):
        scale = np.maximum(np.abs(slow).max(axis=1), 1e-300)
        tolerance = 1e-11 if name == "nis" else 1e-12
        assert np.all(np.abs(fast - slow).max(axis=1) <= tolerance * scale), name


def test_the_mean_follows_the_integrator_and_the_spread_the_covariance_integrator(arm):
    """The central sigma point (the predicted mean) is stepped by ``integrator``, the other
    points' offsets from it by ``covariance_integrator``: with a small P the default (RK4 mean,
    Euler spread) predicts the all-RK4 filter's mean to within the curvature term, while an
    Euler mean is off by Te²/2 ω̇; its covariance is the all-RK4 one to O(Te)."""
    rng = np.random.default_rng(5)
    x_hat = np.concatenate([rng.uniform(-1, 1, 3), rng.uniform(-2, 2, 3), [0.1, 0.2, 0.3]])
    P, Q, R = 1e-8 * np.eye(9), 1e-10 * np.eye(9), 1e-2 * np.eye(6)
    tau, y = np.array([3.0, 20.0, 5.0]), np.full(6, np.nan)  # nothing measured: the prediction

    def predicted(options):
        out = _call(filter_step(arm, "jukf", options), x_hat, P, Q, R, tau, y)
        return out[0].ravel(), out[1]

    x_default, P_default = predicted(FilterOptions())
    x_rk4, P_rk4 = predicted(FilterOptions(covariance_integrator="rk4"))
    x_euler, _ = predicted(FilterOptions(integrator="euler", covariance_integrator="euler"))
    assert FilterOptions().covariance_integrator == "euler" != FilterOptions().integrator
    assert np.abs(x_default - x_rk4).max() < 1e-11
    assert np.abs(x_euler - x_rk4).max() > 1e-7
    assert 0 < np.abs(P_default - P_rk4).max() < 1e-2 * np.abs(P_rk4).max()


@pytest.mark.parametrize("robot", ["A465", "planar2.urdf", "arm6.urdf"])
def test_the_signature_by_the_sigma_points_is_the_derivatives(robot, arm):
    """signature_scheme "sigma" propagates the loss signature by the sigma points' central
    differences (A S, then S⁻¹): with a small P that is the directional derivatives' A Σ + B
    to the differences' second-order error, on every arm ("auto" takes the arm's cheaper
    one: the A465's derivatives, a URDF arm's sigma points)."""
    if robot != "A465":
        pytest.importorskip("adam", reason="adam-robotics (the urdf extra) is not installed")
        from pathlib import Path

        from hrftc_gen.symbolic.config import robot_from_file
        from hrftc_gen.symbolic.model import Discretisation
        robots = Path(__file__).resolve().parents[1] / "hrftc_gen" / "robots"
        arm = robot_from_file(robots / robot).arm(Discretisation())
    assert arm.signature_scheme == ("derivative" if robot == "A465" else "sigma")
    n = arm.n
    rng = np.random.default_rng(8)
    x_hat = np.concatenate([rng.uniform(-1, 1, n), rng.uniform(-2, 2, n), rng.uniform(0, 0.3, n)])
    P, Q, R = _spd(rng, 3 * n, 1e-4), 1e-10 * np.eye(3 * n), 1e-5 * np.eye(2 * n)
    tau, y = rng.uniform(-10, 10, n), np.full(2 * n, np.nan)  # the prediction alone
    signatures = []
    for scheme in ("derivative", "sigma"):
        options = FilterOptions(gate_patience=FilterOptions.default_gate_patience(n),
                                signature_scheme=scheme)
        step = filter_step(arm, "ajukf", options)
        stats = np.zeros(step.n_stats)
        step.split_stats(stats)["signature"][:] = np.random.default_rng(9).normal(size=2 * n * n)
        out = _call(step, x_hat, P, Q, R, tau, y, stats, k=500.0)
        signatures.append(step.split_stats(out[4].ravel())["signature"])
    exact, fitted = signatures
    assert np.abs(fitted - exact).max() < 1e-6 * np.abs(exact).max()


def test_a_loss_pushed_past_its_bound_takes_what_it_is_correlated_with_along(arm):
    """loss_bounds "project": the losses the update pushed out of (−slack, 1 + slack) are set on
    the bounds they crossed and the whole estimate moved to its conditional mean given them,
    x̂ − P[:, A] P[A, A]⁻¹ (ρ̂A − bounds); "clip" moves those losses alone. P is the same
    either way, and "auto" is the arm's: clip for the A465, project for a URDF arm."""
    rng = np.random.default_rng(12)
    x_hat = np.concatenate([rng.uniform(-1, 1, 3), rng.uniform(-2, 2, 3), [0.1, 0.2, 0.3]])
    P = _spd(rng, 9, 0.1)
    P[6:, 6:] += 10 * np.eye(3)  # the losses' wide prior
    Q, R, tau = 1e-8 * np.eye(9), 1e-4 * np.eye(6), np.array([3.0, 20.0, 5.0])

    def stepped(y, **options):
        out = _call(filter_step(arm, "jukf", FilterOptions(**options)), x_hat, P, Q, R, tau, y,
                    k=500.0)
        return out[0].ravel(), out[1]

    # velocities the losses must explain: all three losses out of range, then one alone
    for offsets, crossed in (([0.3, -0.4, 0.5], 3), ([0.0, 0.0, 0.3], 1)):
        y = x_hat[:6] + np.concatenate([np.zeros(3), offsets])
        free, P_free = stepped(y, jump_slack=10.0)
        clipped, P_clipped = stepped(y, loss_bounds="clip")
        projected, P_projected = stepped(y, loss_bounds="project")
        active = [j for j in range(6, 9) if not -0.2 <= free[j] <= 1.2]
        assert len(active) == crossed, free[6:]
        bounds = np.clip(free[active], -0.2, 1.2)
        expected = free - P_free[:, active] @ np.linalg.solve(P_free[np.ix_(active, active)],
                                                                free[active] - bounds)
        assert np.allclose(expected[active], bounds, atol=1e-12)
        assert all(-0.2 <= v <= 1.2 for v in expected[6:])  # no loss pushed out by the rest
        assert np.abs(projected - expected).max() < 1e-9 * np.abs(expected).max()
        assert np.array_equal(clipped[:6], free[:6]) and not np.allclose(projected[:6], free[:6])
        assert np.array_equal(P_clipped, P_free) and np.array_equal(P_projected, P_free)
    assert filter_step(arm, "ajukf").loss_bounds == arm.loss_bounds == "clip"
    assert SerialArm.loss_bounds == "project"


def test_adaptive_filters_read_only_the_diagonals_of_their_noise_estimates(arm):
    """Q̂, R̂ of the AUKF and AJUKF are diagonal estimates (one variance a channel): a full
    matrix handed in acts as its diagonal; the UKF's fixed Q, R are used whole."""
    rng = np.random.default_rng(6)
    x_hat = np.concatenate([rng.uniform(-1, 1, 3), rng.uniform(-2, 2, 3), [0.1, 0.2, 0.3]])
    P, tau = _spd(rng, 9, 0.1), np.array([3.0, 20.0, 5.0])
    Q, R = _spd(rng, 9, 0.01), _spd(rng, 6, 0.02)
    y = x_hat[:6] + rng.normal(scale=0.05, size=6)
    for variant, n, same in (("ajukf", 9, True), ("aukf", 6, True), ("ukf", 6, False)):
        step = filter_step(arm, variant)
        args = (x_hat[:n], P[:n, :n])
        full = _call(step, *args, Q[:n, :n], R, tau, y)
        diagonal = _call(step, *args, np.diag(np.diag(Q[:n, :n])), np.diag(np.diag(R)), tau, y)
        assert all(np.array_equal(a, b) for a, b in zip(full, diagonal)) == same, variant
