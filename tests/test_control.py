"""The control laws of hrftc_gen.symbolic.control: H∞ design, sliding-mode laws, compensation,
switch."""

import numpy as np
import pytest

from hrftc_gen.symbolic.config import config_from_dict
from hrftc_gen.symbolic.control import ControlLaws, ControlOptions
from hrftc_gen.errors import InputError


@pytest.fixture(scope="module")
def laws(arm):
    return ControlLaws(arm)


def test_hinf_design_meets_its_bound_and_is_stable(laws):
    import control
    h = laws.hinf
    assert h.gamma == pytest.approx(ControlOptions().hinf_gamma_margin * h.gamma_opt)
    assert h.closed_loop_norm < h.gamma
    assert h.phase_margin_deg > 30 and h.crossover_rad_s > 1.0
    Ad, Bd, Cd, Dd = h.discrete
    assert np.all(np.abs(np.linalg.eigvals(Ad)) < 1)  # the discrete controller is stable
    # The sampled loop: the joint's double integrator at Te with the discrete controller.
    joint = control.c2d(control.ss([[0, 1], [0, 0]], [[0], [1]], np.eye(2), np.zeros((2, 1))),
                        h.Te, "zoh")
    loop = control.feedback(joint, control.ss(Ad, Bd, Cd, Dd, h.Te), sign=1)
    assert np.all(np.abs(loop.poles()) < 1)


def test_gamma_iteration_finds_the_optimum(laws):
    # Just below γopt no controller exists; at γopt one does (SB10FD's admissibility test).
    from hrftc_gen.symbolic.control import _suboptimal_controller, generalised_plant
    P = generalised_plant(ControlOptions())
    assert _suboptimal_controller(P, laws.hinf.gamma_opt) is not None
    assert _suboptimal_controller(P, 0.99 * laws.hinf.gamma_opt) is None


@pytest.mark.parametrize("key, value", [("hinf_noise_position", 1e6),
                                        ("hinf_steady_error", 1e-9)])
def test_infeasible_weights_are_a_clear_error(key, value):
    with pytest.raises(InputError) as error:
        config_from_dict({"control": {key: value}}, "weights.toml")
    message = str(error.value)
    assert message.startswith("weights.toml: control.hinf_*") and "\n" not in message


@pytest.mark.parametrize("p, q", [(4, 3), (7, 3), (3, 3)])
def test_ntsm_exponents_must_be_odd_with_ratio_between_one_and_two(p, q):
    with pytest.raises(InputError, match="odd integers with 1 < p/q < 2"):
        config_from_dict({"control": {"ntsm_p": p, "ntsm_q": q}}, "c.toml")


def test_sliding_mode_laws_are_finite_and_bounded_for_negative_rates(laws):
    o = laws.options
    rng = np.random.default_rng(1)
    e, edot, alpha = (rng.uniform(-3, 3, (3, 500)) for _ in range(3))
    for f, bound in ((laws.ntsm_law, lambda d: o.ntsm_beta * o.ntsm_q / o.ntsm_p
                      * np.abs(d) ** (2 - o.ntsm_p / o.ntsm_q) + o.ntsm_gain),
                     (laws.smc_law, lambda d: o.smc_lambda * np.abs(d) + o.smc_gain)):
        v = np.asarray(f.map(500)(e, edot, alpha))
        assert np.all(np.isfinite(v))
        assert np.all(np.abs(v - alpha) <= bound(edot) + 1e-12)
        assert np.allclose(np.asarray(f(np.zeros(3), np.zeros(3), alpha[:, 0])).ravel(),
                           alpha[:, 0])  # on the reference: the reference's acceleration


def test_ntsm_law_drives_a_double_integrator_to_its_surface(laws):
    # ë = v − θ̈d from e = 0.3, ė = −1: the terminal law settles it without overshooting far.
    e, edot, Te = np.full(3, 0.3), np.full(3, -1.0), 1e-3
    for _ in range(3000):
        v = np.asarray(laws.ntsm_law(e, edot, np.zeros(3))).ravel()
        e, edot = e + Te * edot, edot + Te * v
    assert np.all(np.abs(e) < 2e-3)


def test_compensation_is_bounded_and_exact_for_healthy_arm(laws, arm):
    theta, omega, v = np.array([0.1, -0.4, 0.7]), np.array([0.5, -1, 2]), np.array([3, -2, 1.0])
    healthy = np.asarray(arm.inverse_dynamics(theta, omega, v)).ravel()
    fl = laws.feedback_linearisation
    assert np.array_equal(np.asarray(fl(theta, omega, v, np.zeros(3))).ravel(), healthy)
    assert np.allclose(np.asarray(fl(theta, omega, v, [0.5, 0.0, -0.2])).ravel(),
                       healthy * [2.0, 1.0, 1.0])  # ρ̂ < 0 is read as healthy
    worst = np.asarray(fl(theta, omega, v, [1.0, 5.0, 0.999])).ravel()
    assert np.allclose(worst, healthy / (1 - laws.options.loss_bound))


def test_switch_stays_on_hinf_below_the_threshold_and_leaves_above(laws):
    switch, thr = laws.fuzzy_switch, 0.04
    held, mu, phi1 = (np.asarray(v).ravel() for v in switch([0.039, 0.0, 0.01], np.zeros(3), 1, thr))
    assert phi1[0] == 1.0 and np.all(mu == 1.0)
    held, mu, phi1 = (np.asarray(v).ravel() for v in switch([0.3, 0.0, 0.01], np.zeros(3), 1, thr))
    assert phi1[0] == 0.0 and mu[0] == 0.0
    # Disarmed (warm-up): nothing moves whatever the residual.
    _, _, phi1 = switch([0.9, 0.9, 0.9], np.zeros(3), 0, thr)
    assert float(phi1) == 1.0
    # Defined for a zero threshold and NaN-free for every residual sign.
    out = switch([-1.0, 0.0, 2.0], np.zeros(3), 1, 0.0)
    assert all(np.all(np.isfinite(np.asarray(v))) for v in out)


def test_switch_cannot_chatter_when_the_residual_hovers_at_the_threshold(laws):
    """Residual around the threshold with noise for 2 s, then back to 0: φ1 drops once, then
    only climbs, and only after the residual has gone; it is back at 1 within b·T/r."""
    switch, thr, Te = laws.fuzzy_switch, 0.04, laws.arm.Te
    rng = np.random.default_rng(3)
    held, phi = np.zeros(3), []
    residuals = np.concatenate([thr * (1.6 + 0.8 * rng.standard_normal(2000)), np.zeros(8000)])
    for eps in residuals:
        held, _, phi1 = switch([eps, 0.0, 0.0], held, 1, thr)
        held, phi = np.asarray(held).ravel(), phi + [float(phi1)]
    phi = np.array(phi)
    steps = np.diff(phi)
    assert phi[2000:].min() >= phi[1999] - 1e-12 and np.all(steps[2000:] >= -1e-12)
    direction_changes = np.count_nonzero(np.diff(np.sign(steps[np.abs(steps) > 1e-12])))
    assert direction_changes <= 1  # down (once held above 2T), then up: no oscillation
    o = laws.options
    back = 2000 + np.flatnonzero(phi[2000:] >= 1.0)[0]
    assert (back - 2000) * Te <= (residuals[:2000].max() - thr) / o.switch_recovery_rate + 0.01
