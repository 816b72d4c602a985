"""The model of a serial arm from its URDF (hrftc_gen/symbolic/urdf.py, through adam-robotics)
against Pinocchio, an independent implementation of the same rigid-body algorithms."""

from pathlib import Path

import casadi as ca
import numpy as np
import pytest

pytest.importorskip("adam", reason="adam-robotics (the urdf extra) is not installed")
pin = pytest.importorskip("pinocchio", reason="Pinocchio is not installed (pip install '.[oracle]')")

from hrftc_gen.symbolic.urdf import GRAVITY, UrdfArm  # noqa: E402

ROBOTS = Path(__file__).resolve().parents[1] / "hrftc_gen" / "robots"
STATES = 1000

#: A 4-joint arm written for the tests and nowhere else (tests/data/unseen4.urdf): a yaw joint, a
#: pitch joint, a continuous one about a tilted axis and a prismatic one, offsets and inertias off
#: the axes, a fixed tool link with its own mass.
FOUR_JOINTS = (Path(__file__).resolve().parent / "data" / "unseen4.urdf").read_text()


def _urdfs(tmp_path_factory):
    unseen = tmp_path_factory.mktemp("urdf") / "unseen4.urdf"
    unseen.write_text(FOUR_JOINTS)
    return [ROBOTS / "planar2.urdf", ROBOTS / "arm6.urdf", unseen]


@pytest.fixture(scope="module", params=["planar2", "arm6", "unseen4"])
def robot(request, tmp_path_factory):
    path = {p.stem: p for p in _urdfs(tmp_path_factory)}[request.param]
    # Pinocchio gives a continuous joint the configuration (cos q, sin q); as a revolute joint
    # it has the same kinematics and the angle q itself.
    text = path.read_text().replace('type="continuous"', 'type="revolute"').replace(
        '<axis xyz="0 0.6 0.8"/>', '<axis xyz="0 0.6 0.8"/><limit lower="-9" upper="9"'
        ' effort="50" velocity="2"/>')
    model = pin.buildModelFromXML(text)
    model.gravity.linear = np.array([0.0, 0.0, -GRAVITY])
    return UrdfArm(path), model


def _states(n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-np.pi, np.pi, (STATES, n)), rng.uniform(-3.0, 3.0, (STATES, n))


def test_the_model_equals_pinocchios(robot):
    """D = crba, C q̇ + g = rnea(q, q̇, 0), g = computeGeneralizedGravity, the Christoffel
    C = computeCoriolisMatrix and the dynamics' acceleration under a torque and a loss (one
    RNEA and D's Cholesky factor) = aba, to 1e-10 at 1,000 random states (the acceleration
    relative to its largest entry; the joints' damping and friction, which Pinocchio's
    algorithms leave out, taken off)."""
    arm, model = robot
    data = model.createData()
    assert model.nq == model.nv == arm.n
    q, qd = _states(arm.n)
    many = STATES
    # a mapped matrix output is the matrices side by side: (n, n * many)
    D = np.asarray(arm.mass_matrix.map(many)(q.T)).reshape(arm.n, arm.n, many, order="F")
    h = np.asarray(arm.bias.map(many)(q.T, qd.T)).T
    g = np.asarray(arm.gravity.map(many)(q.T)).T
    C = np.asarray(arm.coriolis_matrix.map(many)(q.T, qd.T)).reshape(arm.n, arm.n, many,
                                                                      order="F")
    friction = np.asarray(ca.Function("f", [arm._qd], [arm.friction_expr(arm._qd)])
                          .map(many)(qd.T)).T
    rng = np.random.default_rng(1)
    tau, rho = rng.uniform(-20.0, 20.0, (many, arm.n)), rng.uniform(0.0, 1.0, (many, arm.n))
    xdot = np.asarray(arm.dynamics.map(many)(np.hstack([q, qd]).T, tau.T, rho.T)).T
    worst = {"D": 0.0, "h": 0.0, "g": 0.0, "C": 0.0, "acceleration": 0.0}
    for k in range(many):
        M = pin.crba(model, data, q[k])
        M = np.triu(M) + np.triu(M, 1).T  # crba fills the upper triangle
        worst["D"] = max(worst["D"], np.abs(D[:, :, k] - M).max())
        worst["h"] = max(worst["h"], np.abs(h[k] - friction[k]
                                            - pin.rnea(model, data, q[k], qd[k],
                                                       np.zeros(arm.n))).max())
        worst["g"] = max(worst["g"], np.abs(g[k] - pin.computeGeneralizedGravity(
            model, data, q[k])).max())
        worst["C"] = max(worst["C"], np.abs(C[:, :, k] - pin.computeCoriolisMatrix(
            model, data, q[k], qd[k])).max())
        # relative to the largest acceleration: D(q) is ill-conditioned at some random
        # configurations of the 6-joint arm, whose accelerations reach 1.7e5
        acceleration = pin.aba(model, data, q[k], qd[k], (1 - rho[k]) * tau[k] - friction[k])
        worst["acceleration"] = max(worst["acceleration"],
                                    np.abs(xdot[k, arm.n:] - acceleration).max()
                                    / max(1.0, np.abs(acceleration).max()))
    assert max(worst.values()) < 1e-10, worst


def test_damping_and_friction_come_from_the_urdf():
    arm = UrdfArm(ROBOTS / "planar2.urdf")
    assert [j.damping for j in arm.chain] == [0.5, 0.3]
    q, qd = np.zeros(2), np.array([0.2, -0.1])
    still = np.asarray(arm.bias(q, np.zeros(2))).ravel()
    moving = np.asarray(arm.bias(q, qd)).ravel()
    expected = np.asarray(arm.coriolis_matrix(q, qd) @ qd).ravel()
    assert np.allclose(moving - still - expected, [0.5 * 0.2, 0.3 * -0.1], atol=1e-12)


def test_a_chosen_chain_holds_the_other_joints_fixed(tmp_path):
    path = tmp_path / "unseen4.urdf"
    path.write_text(FOUR_JOINTS)
    arm = UrdfArm(path, joints=("pitch1", "pitch2"))
    assert arm.n == 2 and arm.joints == ("pitch1", "pitch2")
