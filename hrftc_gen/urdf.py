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

from .errors import InputError
from .model import Discretisation, SerialArm

#: Gravity along -z of the URDF's root frame (m/s², the value both adam and Pinocchio take).
GRAVITY = 9.80665

#: The velocity (rad/s, or m/s) over which Coulomb friction reaches 76 % of its level.
FRICTION_VELOCITY = 0.01

MOVING_JOINTS = {"revolute": "revolute", "continuous": "revolute", "prismatic": "prismatic"}


@dataclass(frozen=True)
class ChainJoint:
    name: str
    kind: str          # revolute or prismatic
    child: str         # the link it moves
    damping: float
    friction: float


def _read(path: str | Path) -> str:
    try:
        return Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) else "not UTF-8 text"
        raise InputError(f"{path}: cannot read the URDF ({reason})") from None


def _parse(path: str | Path, text: str):
    from urdf_parser_py.urdf import URDF

    try:
        return URDF.from_xml_string(text)
    except Exception as exc:  # the parser raises whatever its XML library raises
        first = (str(exc).splitlines() or ["not a URDF"])[0]
        raise InputError(f"{path}: expected a URDF robot description ({first})") from None


def serial_chain(path: str | Path, robot, names: tuple[str, ...] | None) -> tuple[ChainJoint, ...]:
    """The actuated joints, root first: ``names`` in that order, else every movable joint;
    checked to be one chain of revolute or prismatic joints moving links with inertia."""
    joints = {j.name: j for j in robot.joints}
    parent_joint = {j.child: j for j in robot.joints}
    children: dict[str, list] = {}
    for j in robot.joints:
        children.setdefault(j.parent, []).append(j)
    roots = [link.name for link in robot.links if link.name not in parent_joint]
    if len(roots) != 1:
        raise InputError(f"{path}: expected one root link (a tree), found {len(roots)}:"
                         f" {', '.join(sorted(roots)) or 'none'}")
    named = names is not None
    if not named:
        names = tuple(j.name for j in _tree_order(roots[0], children) if j.type != "fixed")
    missing = [n for n in names if n not in joints]
    if missing:
        raise InputError(f"{path}: no joint named {missing[0]!r} (the URDF's joints:"
                         f" {', '.join(joints)})")
    if not names:
        raise InputError(f"{path}: no movable joint to actuate")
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
        chain.append(joint)
    # One chain: each joint's parent link lies below the previous joint's child link.
    for before, after in zip(chain, chain[1:]):
        if not _below(after.parent, before.child, parent_joint):
            hint = "" if named else "; name the actuated chain's joints"
            raise InputError(f"{path}: not a serial chain: joint {after.name!r} does not hang"
                             f" below joint {before.name!r}{hint}")
    links = {link.name: link for link in robot.links}
    result = []
    for joint in chain:
        link = links[joint.child]
        if link.inertial is None or not (link.inertial.mass or 0) > 0:
            raise InputError(f"{path}: link {link.name!r} (moved by joint {joint.name!r}) has no"
                             " inertia: expected an <inertial> with a positive mass")
        dynamics = joint.dynamics
        result.append(ChainJoint(joint.name, MOVING_JOINTS[joint.type], joint.child,
                                 float(getattr(dynamics, "damping", None) or 0.0),
                                 float(getattr(dynamics, "friction", None) or 0.0)))
    return tuple(result)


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
    (:class:`~hrftc_gen.model.SerialArm`)."""

    def __init__(self, path: str | Path, joints: tuple[str, ...] | None = None, *,
                 text: str | None = None, discretisation: Discretisation | None = None):
        """The arm of the URDF file ``path``, or of ``text`` (``path`` then only names it in
        messages: a generated folder's manifest keeps the URDF's text)."""
        text = _read(path) if text is None else text
        robot = _parse(path, text)
        chain = serial_chain(path, robot, tuple(joints) if joints else None)
        super().__init__(len(chain), discretisation)
        self.path = Path(path)
        self.name = robot.name
        self.chain = chain
        self.joints = tuple(j.name for j in chain)
        self._rbd = _rigid_body_algorithms(text, self.joints)
        self._q = ca.SX.sym("q", self.n)
        self._qd = ca.SX.sym("qd", self.n)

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
