"""A serial arm's rigid-body model from a URDF, as CasADi expressions.

D(q), C(q, q̇) q̇ and g(q) come from adam-robotics' CasADi backend (its composite-rigid-body
algorithm and recursive Newton-Euler on the URDF's kinematic tree), for a fixed base: adam
models a floating base, so the base is held at the identity, still, and only the joint rows
and columns are kept. The Coriolis matrix C(q, q̇) itself (the one with C q̇ the velocity
torques that the switch's and laws' equations use) is built from D's Christoffel symbols by
CasADi's derivatives. Joint damping and friction come from each joint's ``<dynamics>``:
viscous damping·q̇, and Coulomb friction smoothed as friction·tanh(q̇ / FRICTION_VELOCITY) so
that the filter's sigma points see a differentiable model.

A URDF is refused with a one-line :class:`~hrftc_gen.errors.InputError` when it cannot be
read, when the actuated joints (all movable ones, or those named) do not form one serial chain
from the root, when one of them is neither revolute (continuous included) nor prismatic (a
prismatic one with an unrotated origin: :func:`_rigid_body_algorithms`), or when a link they
move has no inertia. tests/test_urdf.py holds the model to Pinocchio's.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import casadi as ca
import numpy as np

from ..errors import InputError
from ..tomlfile import read_text
from .model import Discretisation, SerialArm

#: Gravity along -z of the URDF's root frame (m/s², the value both adam and Pinocchio take).
GRAVITY = 9.80665

#: The velocity (rad/s, or m/s) over which Coulomb friction reaches 76 % of its level.
FRICTION_VELOCITY = 0.01

MOVING_JOINTS = {"revolute": "revolute", "continuous": "revolute", "prismatic": "prismatic"}

#: The most actuated joints an arm may have: the filter's state grows as 3n and its C as about
#: n³ (six joints: 15 MB of C, minutes to compile).
MAX_JOINTS = 12


@dataclass(frozen=True)
class ChainJoint:
    name: str
    kind: str          # revolute or prismatic
    child: str         # the link it moves
    damping: float
    friction: float


def _parse(path: str | Path, text: str):
    from urdf_parser_py.urdf import URDF

    try:
        return URDF.from_xml_string(text)
    except Exception as exc:  # the parser raises whatever its XML library raises
        said = "; ".join(line.strip() for line in str(exc).splitlines() if line.strip())
        raise InputError(f"{path}: expected a URDF robot description"
                         f" ({said[:300] or 'not a URDF'})") from None


def _check_tree(path: str | Path, robot) -> str:
    """Links and joints each defined once; every joint between two links the URDF defines, not
    a link and itself; each link below at most one joint, and every link reached from the one
    root (a tree: no loop). Returns the root."""
    for kind, items in (("link", robot.links), ("joint", robot.joints)):
        seen = set()
        for item in items:
            if item.name in seen:
                raise InputError(f"{path}: {kind} {item.name!r} is defined twice")
            seen.add(item.name)
    links = {link.name for link in robot.links}
    parent_of: dict[str, str] = {}
    for joint in robot.joints:
        for end in (joint.parent, joint.child):
            if end not in links:
                raise InputError(f"{path}: joint {joint.name!r} names link {end!r}, which the"
                                 " URDF does not define")
        if joint.parent == joint.child:
            raise InputError(f"{path}: joint {joint.name!r} connects link {joint.child!r} to"
                             " itself")
        if joint.child in parent_of:
            raise InputError(f"{path}: link {joint.child!r} hangs below two joints"
                             f" ({parent_of[joint.child]!r} and {joint.name!r}): expected a tree")
        parent_of[joint.child] = joint.name
    roots = sorted(links - set(parent_of))
    if len(roots) != 1:
        raise InputError(f"{path}: expected one root link (a tree), found {len(roots)}:"
                         f" {', '.join(repr(r) for r in roots[:10]) or 'none'}")
    reached, pending = {roots[0]}, [roots[0]]
    while pending:
        link = pending.pop()
        for joint in robot.joints:
            if joint.parent == link and joint.child not in reached:
                reached.add(joint.child)
                pending.append(joint.child)
    unreached = sorted(links - reached)
    if unreached:
        raise InputError(f"{path}: link {unreached[0]!r} is not connected to the root"
                         f" {roots[0]!r} (a loop of joints?): expected a tree")
    return roots[0]


def _finite(values) -> bool:
    return all(np.isfinite(float(v)) for v in values)


def _check_link(path: str | Path, link, joint_name: str | None) -> None:
    """A link's <inertial>: a positive finite mass and a finite, positive definite inertia
    (``joint_name``: the actuated joint that moves it, which needs one)."""
    inertial = link.inertial
    moved = f" (moved by joint {joint_name!r})" if joint_name else ""
    if inertial is None:
        if joint_name:
            raise InputError(f"{path}: link {link.name!r}{moved} has no inertia: expected an"
                             " <inertial> with a positive mass")
        return
    mass = inertial.mass
    if not (mass is not None and np.isfinite(mass) and mass > 0):
        raise InputError(f"{path}: link {link.name!r}{moved} has mass {mass}: expected a"
                         " positive finite number")
    inertia = inertial.inertia
    if inertia is None:
        raise InputError(f"{path}: link {link.name!r} has an <inertial> without <inertia>")
    matrix = np.array([[inertia.ixx, inertia.ixy, inertia.ixz],
                       [inertia.ixy, inertia.iyy, inertia.iyz],
                       [inertia.ixz, inertia.iyz, inertia.izz]], dtype=float)
    if not np.all(np.isfinite(matrix)) or np.linalg.eigvalsh(matrix).min() < 0:
        raise InputError(f"{path}: link {link.name!r}: its inertia is not finite and positive"
                         " semidefinite, expected the inertia matrix about its centre of mass")
    origin = inertial.origin
    if origin is not None and not _finite(list(origin.xyz or ()) + list(origin.rpy or ())):
        raise InputError(f"{path}: link {link.name!r}: its inertial origin is not finite")


def serial_chain(path: str | Path, robot, names: tuple[str, ...] | None) -> tuple[ChainJoint, ...]:
    """The actuated joints, root first: ``names`` in that order, else every movable joint;
    checked to be one chain of revolute or prismatic joints moving links with inertia. An
    actuated joint without <axis> or <origin> gets URDF's defaults (x, the identity), and its
    axis is made a unit vector (as urdfdom and Pinocchio read it), on ``robot`` itself."""
    root = _check_tree(path, robot)
    joints = {j.name: j for j in robot.joints}
    parent_joint = {j.child: j for j in robot.joints}
    children: dict[str, list] = {}
    for j in robot.joints:
        children.setdefault(j.parent, []).append(j)
    named = names is not None
    if not named:
        names = tuple(j.name for j in _tree_order(root, children) if j.type != "fixed")
    missing = [n for n in names if n not in joints]
    if missing:
        shown = ", ".join(repr(n) for n in list(joints)[:20]) + (", ..." if len(joints) > 20 else "")
        raise InputError(f"{path}: no joint named {missing[0]!r} (the URDF's joints: {shown})")
    twice = [n for i, n in enumerate(names) if n in names[:i]]
    if twice:
        raise InputError(f"{path}: joint {twice[0]!r} is named twice among the actuated joints")
    if not names:
        raise InputError(f"{path}: no movable joint to actuate")
    if len(names) > MAX_JOINTS:
        raise InputError(f"{path}: {len(names)} actuated joints: expected at most {MAX_JOINTS}"
                         " (name the chain's joints)")
    chain = []
    for name in names:
        joint = joints[name]
        if joint.type == "prismatic" and joint.origin is not None and any(
                abs(a) > 0 for a in (joint.origin.rpy or ())):
            raise InputError(f"{path}: prismatic joint {name!r} has a rotated origin (rpy"
                             f" {' '.join(f'{a:g}' for a in joint.origin.rpy)}): not supported"
                             " yet (adam-robotics 0.5.0 moves such a joint along its axis in"
                             " the parent's frame, not its own); rotate the parent link's"
                             " frame instead")
        if joint.type not in MOVING_JOINTS:
            raise InputError(f"{path}: joint {name!r} is {joint.type}: expected revolute,"
                             " continuous or prismatic on the actuated chain")
        if joint.mimic is not None:
            raise InputError(f"{path}: joint {name!r} mimics joint {joint.mimic.joint!r}:"
                             " expected independent actuated joints")
        _normalise(path, joint)
        chain.append(joint)
    # One chain: each joint's parent link lies below the previous joint's child link.
    for before, after in zip(chain, chain[1:]):
        if not _below(after.parent, before.child, parent_joint):
            hint = "" if named else "; name the actuated chain's joints"
            raise InputError(f"{path}: not a serial chain: joint {after.name!r} does not hang"
                             f" below joint {before.name!r}{hint}")
    moved_by = {joint.child: joint.name for joint in chain}
    for link in robot.links:
        _check_link(path, link, moved_by.get(link.name))
    result = []
    for joint in chain:
        dynamics = joint.dynamics
        damping = float(getattr(dynamics, "damping", None) or 0.0)
        friction = float(getattr(dynamics, "friction", None) or 0.0)
        for what, value in (("damping", damping), ("friction", friction)):
            if not (np.isfinite(value) and value >= 0):
                raise InputError(f"{path}: joint {joint.name!r}: {what} {value:g}, expected a"
                                 " finite number >= 0")
        result.append(ChainJoint(joint.name, MOVING_JOINTS[joint.type], joint.child, damping,
                                 friction))
    return tuple(result)


def _normalise(path: str | Path, joint) -> None:
    """URDF's defaults for a joint's missing <axis> (x) and <origin> (the identity), the axis
    made a unit vector; refused when not finite or of length 0."""
    from urdf_parser_py.urdf import Pose

    if joint.origin is None:
        joint.origin = Pose(xyz=[0.0, 0.0, 0.0], rpy=[0.0, 0.0, 0.0])
    joint.origin.xyz = list(joint.origin.xyz or [0.0, 0.0, 0.0])
    joint.origin.rpy = list(joint.origin.rpy or [0.0, 0.0, 0.0])
    if not _finite(joint.origin.xyz + joint.origin.rpy):
        raise InputError(f"{path}: joint {joint.name!r}: its origin is not finite")
    axis = np.array(joint.axis if joint.axis is not None else [1.0, 0.0, 0.0], dtype=float)
    length = float(np.linalg.norm(axis)) if np.all(np.isfinite(axis)) else float("nan")
    if not (np.isfinite(length) and length > 1e-12):
        raise InputError(f"{path}: joint {joint.name!r}: axis"
                         f" {' '.join(f'{a:g}' for a in axis)}, expected a finite vector of"
                         " nonzero length")
    joint.axis = [float(a) for a in axis / length] if abs(length - 1.0) > 1e-15 else list(axis)


def _tree_order(root: str, children: dict) -> list:
    """The joints depth first from ``root``."""
    order, pending = [], list(reversed(children.get(root, [])))
    while pending:
        joint = pending.pop()
        order.append(joint)
        pending.extend(reversed(children.get(joint.child, [])))
    return order


def _below(link: str, ancestor: str, parent_joint: dict) -> bool:
    """Whether ``link`` is ``ancestor`` or hangs below it."""
    while True:
        if link == ancestor:
            return True
        if link not in parent_joint:
            return False
        link = parent_joint[link].parent


def _rigid_body_algorithms(text: str, joints: tuple[str, ...]):
    """adam's CRBA and RNEA on the URDF ``text`` with ``joints`` actuated (what its
    KinDynComputations builds), each prismatic joint's motion subspace corrected first:
    adam-robotics 0.5.0 stacks the axis on three 3-vectors of zeros (12 rows, not 6), so its
    CRBA fails on any arm with one. The spatial algebra is adam's: linear part first. (Its
    prismatic transform also adds q·axis in the parent's frame, right only for an unrotated
    origin: :func:`serial_chain` refuses the others.)"""
    from adam.casadi.casadi_like import SpatialMath
    from adam.core import RBDAlgorithms
    from adam.model import Model, build_model_factory

    math = SpatialMath()
    model = Model.build(factory=build_model_factory(description=text, math=math),
                        joints_name_list=list(joints))
    for joint in model.joints.values():
        if joint.type == "prismatic":
            joint.motion_subspace = _prismatic_subspace(joint, math)
    return RBDAlgorithms(model=model, math=math)


def _prismatic_subspace(joint, math):
    def motion_subspace():
        zero = math.zeros(1)
        return math.vertcat(joint.axis[0], joint.axis[1], joint.axis[2], zero, zero, zero)
    return motion_subspace


class UrdfArm(SerialArm):
    """A serial arm of n joints from a URDF (module docstring): its model as CasADi Functions
    of the joint positions q and velocities q̇ (rad and rad/s for a revolute joint, m and m/s
    for a prismatic one), every other Function derived from it as for the A465
    (:class:`~hrftc_gen.symbolic.model.SerialArm`)."""

    def __init__(self, path: str | Path, joints: tuple[str, ...] | None = None, *,
                 text: str | None = None, discretisation: Discretisation | None = None):
        """The arm of the URDF file ``path``, or of ``text`` (``path`` then only names it in
        messages: a generated folder's manifest keeps the URDF's text)."""
        text = read_text(path, "a URDF file") if text is None else text
        robot = _parse(path, text)
        chain = serial_chain(path, robot, tuple(joints) if joints else None)
        # adam reads the URDF itself: it is given the robot as serial_chain left it, with the
        # defaults filled in and the axes normalised.
        text = robot.to_xml_string()
        super().__init__(len(chain), discretisation)
        self.path = Path(path)
        self.name = robot.name
        self.chain = chain
        self.joints = tuple(j.name for j in chain)
        self._rbd = _rigid_body_algorithms(text, self.joints)
        self._q = ca.SX.sym("q", self.n)
        self._qd = ca.SX.sym("qd", self.n)
        self._check_mass_matrix(robot)

    def _check_mass_matrix(self, robot) -> None:
        """D(q) positive definite, and not nearly singular, at 32 seeded configurations
        (revolute joints anywhere, prismatic ones within their limits): a joint that moves no
        mass or inertia about its axis (a point mass on it) would make the filter's model and
        the linearising law divide by zero."""
        limits = {j.name: j.limit for j in robot.joints}
        rng = np.random.default_rng(0)
        low, high = [], []
        for joint in self.chain:
            limit = limits[joint.name]
            if joint.kind == "prismatic" and limit is not None and limit.lower is not None \
                    and limit.upper is not None and limit.lower < limit.upper:
                low.append(limit.lower), high.append(limit.upper)
            else:
                low.append(-np.pi if joint.kind == "revolute" else -0.5)
                high.append(np.pi if joint.kind == "revolute" else 0.5)
        many = 32
        q = rng.uniform(low, high, size=(many, self.n))
        D = np.asarray(self.mass_matrix.map(many)(q.T)).reshape(self.n, self.n, many, order="F")
        for k in range(many):
            eigenvalues = np.linalg.eigvalsh(0.5 * (D[:, :, k] + D[:, :, k].T))
            if not (np.all(np.isfinite(eigenvalues))
                    and eigenvalues.min() > 1e-9 * max(1.0, eigenvalues.max())):
                raise InputError(
                    f"{self.path}: the mass matrix D(q) is singular or not finite at q ="
                    f" [{', '.join(f'{v:.3g}' for v in q[k])}] (least eigenvalue"
                    f" {eigenvalues.min():.3g}): expected every actuated joint to move mass or"
                    " inertia about its axis")

    @property
    def joint_kinds(self) -> tuple[str, ...]:
        return tuple(j.kind for j in self.chain)

    # -- expressions ---------------------------------------------------------------------------
    def mass_matrix_expr(self, theta: ca.SX) -> ca.SX:
        """D(q), n × n, symmetric (CRBA)."""
        mass, _ = self._rbd.crba(ca.SX.eye(4), theta)
        return ca.SX(mass.array)[6:, 6:]

    def _rnea(self, q: ca.SX, qd: ca.SX, gravity) -> ca.SX:
        h = self._rbd.rnea(ca.SX.eye(4), q, ca.SX.zeros(6), qd, gravity)
        return ca.SX(h.array)[6:]

    def gravity_expr(self, theta: ca.SX) -> ca.SX:
        """g(q), n."""
        return self._rnea(theta, ca.SX.zeros(self.n), np.array([0, 0, -GRAVITY, 0, 0, 0]))

    def velocity_torque_expr(self, theta: ca.SX, omega: ca.SX) -> ca.SX:
        """C(q, q̇) q̇: the Coriolis and centrifugal torques, n (RNEA without gravity, cheaper
        than the matrix times q̇)."""
        return self._rnea(theta, omega, np.zeros(6))

    def _rest_torque(self, theta: ca.SX, omega: ca.SX) -> ca.SX:
        """C(q, q̇) q̇ + g(q) from one RNEA (its kinematics shared: two cost 30 % more on a
        6-joint arm)."""
        return self._rnea(theta, omega, np.array([0, 0, -GRAVITY, 0, 0, 0]))

    def forcing_expr(self, theta: ca.SX, omega: ca.SX, tau: ca.SX, rho: ca.SX) -> ca.SX:
        """(I − ρ) τ − C(q, q̇) q̇ − g(q) − friction."""
        return (1 - rho) * tau - self._rest_torque(theta, omega) - self.friction_expr(omega)

    def inverse_dynamics_expr(self, theta: ca.SX, omega: ca.SX, alpha: ca.SX) -> ca.SX:
        """D(q) α + C(q, q̇) q̇ + g(q) + friction."""
        return (self.mass_matrix_expr(theta) @ alpha + self._rest_torque(theta, omega)
                + self.friction_expr(omega))

    def acceleration_expr(self, theta: ca.SX, forcing: ca.SX) -> ca.SX:
        """D(q)⁻¹ ``forcing`` by D's Cholesky factor (D is positive definite: checked at
        construction), a quarter cheaper than CasADi's general symbolic solve (QR) on a
        6-joint arm."""
        upper = ca.chol(self.mass_matrix_expr(theta))
        return ca.solve(upper, ca.solve(upper.T, forcing))

    def coriolis_matrix_expr(self, theta: ca.SX, omega: ca.SX) -> ca.SX:
        """C(q, q̇) from D's Christoffel symbols: C_ij = Σ_k ½ (∂D_ij/∂q_k + ∂D_ik/∂q_j −
        ∂D_jk/∂q_i) q̇_k, so that C q̇ is the velocity torque and Ḋ − 2C is skew."""
        q = ca.SX.sym("q", self.n)  # D's derivatives need a symbol, then θ is put in
        mass = self.mass_matrix_expr(q)
        dD = [ca.jacobian(mass[:, j], q) for j in range(self.n)]  # dD[j][i, k] = ∂D_ij/∂q_k
        rows = []
        for i in range(self.n):
            rows.append(ca.horzcat(*[
                sum(0.5 * (dD[j][i, k] + dD[k][i, j] - dD[k][j, i]) * omega[k]
                    for k in range(self.n)) for j in range(self.n)]))
        return ca.substitute(ca.vertcat(*rows), q, theta)

    def friction_expr(self, omega: ca.SX) -> ca.SX:
        """Damping·q̇ + friction·tanh(q̇ / FRICTION_VELOCITY), the URDF's <dynamics>."""
        damping = ca.DM([j.damping for j in self.chain])
        friction = ca.DM([j.friction for j in self.chain])
        return damping * omega + friction * ca.tanh(omega / FRICTION_VELOCITY)

    @cached_property
    def gravity(self) -> ca.Function:
        return ca.Function("gravity", [self._q], [self.gravity_expr(self._q)], ["theta"], ["g"])
