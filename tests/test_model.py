"""Facts of docs/model.md that the symbolic A465 model must satisfy."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

import casadi as ca

from hrftc_gen.symbolic.model import A465, INTEGRATORS, A465Parameters, Discretisation, N_JOINTS

RNG_SEED = 20161


def _np(value) -> np.ndarray:
    return np.asarray(value, dtype=float)


def test_det_mass_matrix_stays_in_published_band(arm):
    grid = np.linspace(-np.pi, np.pi, 61)
    dets = [np.linalg.det(_np(arm.mass_matrix([0.0, t2, t3]))) for t2 in grid for t3 in grid]
    assert 0.0080 <= min(dets) and max(dets) <= 0.0109


def test_mass_matrix_does_not_depend_on_base_angle(arm):
    theta = np.array([0.0, 0.4, -1.1])
    for t1 in (-3.0, 1.0, 2.5):
        np.testing.assert_array_equal(_np(arm.mass_matrix([t1, *theta[1:]])),
                                      _np(arm.mass_matrix(theta)))


def test_d11_positive_and_structure(arm):
    rng = np.random.default_rng(RNG_SEED)
    for theta in rng.uniform(-np.pi, np.pi, (200, 3)):
        D = _np(arm.mass_matrix(theta))
        assert D[0, 0] > 0
        assert D[0, 1] == D[0, 2] == D[1, 0] == D[2, 0] == 0.0


def test_coriolis_at_rest_is_viscous_diagonal(arm):
    p = arm.parameters
    rng = np.random.default_rng(RNG_SEED)
    for theta in rng.uniform(-np.pi, np.pi, (50, 3)):
        np.testing.assert_array_equal(_np(arm.coriolis_matrix(theta, np.zeros(3))),
                                      np.diag([0.0, p.b10, p.b15]))


def test_inverse_dynamics_round_trip(arm):
    # τ = D v + C ω + g with healthy actuators must give ω̇ = v; with loss ρ, τ/(1 − ρ) does.
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(100):
        x = np.concatenate([rng.uniform(-np.pi, np.pi, 3), rng.uniform(-5, 5, 3)])
        v = rng.uniform(-10, 10, 3)
        rho = rng.uniform(0, 0.95, 3)
        tau = _np(arm.mass_matrix(x[:3])) @ v + _np(arm.bias(x[:3], x[3:])).ravel()
        xdot = _np(arm.dynamics(x, tau / (1 - rho), rho)).ravel()
        np.testing.assert_allclose(xdot[:3], x[3:], rtol=0, atol=0)
        np.testing.assert_allclose(xdot[3:], v, rtol=1e-11, atol=1e-11)


def test_rk4_matches_solve_ivp_over_one_second(arm):
    assert arm.Te == 1e-3
    x0 = -0.5 * np.ones(6)
    tau, rho = np.array([0.8, -0.3, 0.2]), np.zeros(3)
    steps = 1000
    xs = [x0]
    for _ in range(steps):
        xs.append(_np(arm.plant_step(xs[-1], tau, rho)).ravel())
    t = np.arange(steps + 1) * arm.Te
    reference = solve_ivp(lambda _, x: _np(arm.dynamics(x, tau, rho)).ravel(), (0.0, t[-1]), x0,
                          method="DOP853", rtol=1e-10, atol=1e-12, t_eval=t)
    assert reference.success
    assert np.max(np.abs(np.array(xs) - reference.y.T)) <= 1e-6
    assert np.max(np.abs(np.array(xs)[-1] - x0)) > 0.1  # the arm did move


def test_substeps_refine_the_same_step():
    coarse = A465(discretisation=Discretisation(Te=0.01, substeps=1))
    fine = A465(discretisation=Discretisation(Te=0.01, substeps=10))
    x0, tau, rho = -0.5 * np.ones(6), np.array([0.8, -0.3, 0.2]), np.zeros(3)
    exact = solve_ivp(lambda _, x: _np(fine.dynamics(x, tau, rho)).ravel(), (0, 0.01), x0,
                      method="DOP853", rtol=1e-12, atol=1e-14).y[:, -1]
    err_coarse = np.abs(_np(coarse.plant_step(x0, tau, rho)).ravel() - exact).max()
    err_fine = np.abs(_np(fine.plant_step(x0, tau, rho)).ravel() - exact).max()
    assert err_fine < err_coarse / 1000  # RK4 is fourth order: 10x smaller steps, 1e4x less error


@pytest.mark.parametrize("integrator, order", [("euler", 1), ("heun", 2), ("rk4", 4)])
def test_each_integrator_has_its_order(integrator, order):
    """Halving the step divides the error over a fixed interval by 2^order."""
    x0, tau, rho = -0.5 * np.ones(6), np.array([0.8, -0.3, 0.2]), np.array([0.1, 0.0, 0.3])
    exact = solve_ivp(lambda _, x: _np(A465().dynamics(x, tau, rho)).ravel(), (0, 0.02), x0,
                      method="DOP853", rtol=1e-13, atol=1e-14).y[:, -1]
    errors = []
    for substeps in (2, 4):
        arm = A465(discretisation=Discretisation(Te=0.02, substeps=substeps))
        x = ca.SX.sym("x", 6)
        step = ca.Function("step", [x], [arm.plant_step_expr(x, tau, rho, integrator)])
        errors.append(np.abs(_np(step(x0)).ravel() - exact).max())
    assert 2 ** order * 0.8 < errors[0] / errors[1] < 2 ** order * 1.25


def test_rk4_is_the_plant_default(arm):
    x, tau, rho = ca.SX.sym("x", 6), ca.SX.sym("tau", 3), ca.SX.sym("rho", 3)
    default = ca.Function("d", [x, tau, rho], [arm.plant_step_expr(x, tau, rho)])
    assert set(INTEGRATORS) == {"euler", "heun", "rk4"}
    assert default.n_instructions() == arm.plant_step.n_instructions()
    args = (-0.5 * np.ones(6), np.array([0.8, -0.3, 0.2]), np.array([0.1, 0.0, 0.3]))
    assert np.array_equal(_np(default(*args)), _np(arm.plant_step(*args)))


@pytest.mark.parametrize("name, wrt", [("dynamics_jac_x", 0), ("dynamics_jac_tau", 1),
                                       ("dynamics_jac_rho", 2)])
def test_jacobians_match_central_differences(arm, name, wrt):
    rng = np.random.default_rng(RNG_SEED + wrt)
    jacobian = getattr(arm, name)
    h = 1e-6
    for _ in range(50):
        args = [np.concatenate([rng.uniform(-np.pi, np.pi, 3), rng.uniform(-5, 5, 3)]),
                rng.uniform(-20, 20, 3), rng.uniform(0, 0.95, 3)]
        J = _np(jacobian(*args))
        numeric = np.zeros_like(J)
        for j in range(args[wrt].size):
            plus = [a.copy() for a in args]
            minus = [a.copy() for a in args]
            plus[wrt][j] += h
            minus[wrt][j] -= h
            numeric[:, j] = (_np(arm.dynamics(*plus)) - _np(arm.dynamics(*minus))).ravel() / (2 * h)
        np.testing.assert_allclose(J, numeric, rtol=1e-6, atol=1e-6 * max(1.0, np.abs(J).max()))


def test_parameters_live_in_one_place():
    p = A465Parameters(b10=1.5)
    arm = A465(p)
    assert _np(arm.coriolis_matrix([0, 0, 0], [0, 0, 0]))[1, 1] == 1.5
    assert A465Parameters.names() == tuple(f"b{i}" for i in range(1, 18))
    assert len(A465().functions()) == 9
    assert N_JOINTS == 3
