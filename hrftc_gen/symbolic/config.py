"""The generator's configuration: what `hrftc-gen generate --config FILE` reads.

    [parameters]          # overrides of Table 1, any of b1..b17
    b10 = 0.78
    [discretisation]
    Te = 0.001            # sample period, s
    substeps = 1          # RK4 steps per sample
    [filter]              # sigma-point filter options (hrftc_gen.symbolic.estimation.FilterOptions)
    alpha = 0.15
    forgetting = 0.999
    integrator = "rk4"    # the filter's model for the mean: "rk4", "heun" or "euler"
    covariance_integrator = "euler"  # ... for the sigma points' spread and the loss signature
    [control]             # weights and gains of the laws (hrftc_gen.symbolic.control.ControlOptions)
    hinf_bandwidth = 8.0
    ntsm_gain = 40.0
    [robot]               # another arm than the A465: its URDF (path relative to this file)
    urdf = "my_arm.urdf"
    joints = ["shoulder", "elbow"]   # the actuated chain, root first (default: every movable)

Every key has a default (Table 1, Te = 1 ms, one RK4 step per sample, the documented
weights and gains), so no file at all is the paper's arm and our controller. Unknown keys,
wrong types, values out of range and weights for which no H∞ controller exists are errors.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

from .contract import TORQUE_LIMIT
from ..errors import InputError
from .control import ControlOptions, design_hinf
from .estimation import FilterOptions
from .model import A465, A465Parameters, Discretisation, SerialArm, mass_matrix_least_pivots
from ..tomlfile import TableReader, load_toml, read_text

SECTIONS = ("parameters", "discretisation", "filter", "control", "robot")
#: Filter options a config may set (the variant switches and ``structured`` are not options).
FILTER_KEYS = tuple(f.name for f in dataclasses.fields(FilterOptions) if f.metadata)


@dataclass(frozen=True)
class Robot:
    """An arm described by a URDF: its text (what the manifest keeps, so that a generated
    folder is rebuilt from itself) and the actuated joints (None: every movable one)."""

    description: str
    joints: tuple[str, ...] | None = None
    source: str = "URDF"  # where the text came from, for messages

    def arm(self, discretisation: Discretisation) -> SerialArm:
        """The arm (built once per robot and discretisation: a config is checked and then
        built from it, and adam's model and the check of D take a while for six joints)."""
        return _urdf_arm(self, discretisation)

    def as_dict(self) -> dict:
        return {"description": self.description,
                **({"joints": list(self.joints)} if self.joints else {})}


@lru_cache(maxsize=4)
def _urdf_arm(robot: Robot, discretisation: Discretisation) -> SerialArm:
    from .urdf import UrdfArm
    return UrdfArm(robot.source, robot.joints, text=robot.description,
                   discretisation=discretisation)


@dataclass(frozen=True)
class GeneratorConfig:
    parameters: A465Parameters = field(default_factory=A465Parameters)
    discretisation: Discretisation = field(default_factory=Discretisation)
    filter: FilterOptions = field(default_factory=FilterOptions)
    control: ControlOptions = field(default_factory=ControlOptions)
    #: None: the A465 of eq. (43) with ``parameters``; else the URDF's arm.
    robot: Robot | None = None

    def __post_init__(self):
        # Per-joint options left at their defaults take the arm's size (the dataclasses'
        # defaults are the A465's three joints).
        n = self.n_joints
        if len(self.filter.gate_patience) != 2 * n:
            if self.filter.gate_patience != FilterOptions.gate_patience:
                raise InputError(f"filter.gate_patience: expected {2 * n} entries (angles, then"
                                 f" velocities), got {len(self.filter.gate_patience)}")
            object.__setattr__(self, "filter", dataclasses.replace(
                self.filter, gate_patience=FilterOptions.default_gate_patience(n)))
        if len(self.control.tau_max) != n:
            if self.control.tau_max != ControlOptions.tau_max:
                raise InputError(f"control.tau_max: expected {n} entries, one per joint, got"
                                 f" {len(self.control.tau_max)}")
            object.__setattr__(self, "control", dataclasses.replace(
                self.control, tau_max=(TORQUE_LIMIT,) * n))

    @property
    def n_joints(self) -> int:
        return 3 if self.robot is None else self.plant().n

    def plant(self) -> SerialArm:
        # A URDF's arm is built once per robot and discretisation (Robot.arm); the A465's is
        # built fresh, as before, so that callers may hold their own.
        if self.robot is None:
            return A465(self.parameters, self.discretisation)
        return self.robot.arm(self.discretisation)

    def as_dict(self) -> dict:
        filter_options = {name: value for name, value in dataclasses.asdict(self.filter).items()
                          if name in FILTER_KEYS}
        for name, value in filter_options.items():
            if isinstance(value, tuple):
                filter_options[name] = list(value)
        resolved = {"parameters": self.parameters.as_dict(),
                    "discretisation": dataclasses.asdict(self.discretisation),
                    "filter": filter_options,
                    "control": dataclasses.asdict(self.control)}
        if self.robot is not None:
            del resolved["parameters"]  # Table 1 is the A465's
            resolved["robot"] = self.robot.as_dict()
        return resolved

    def sha256(self) -> str:
        """Hash of the resolved configuration (defaults filled in), for the manifest."""
        canonical = json.dumps(self.as_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(canonical.encode()).hexdigest()


def _robot(section: TableReader, base: Path | None) -> Robot:
    """The [robot] section: ``urdf`` (a file, relative to the config's folder) or
    ``description`` (the URDF's text, as a manifest keeps it), and ``joints``."""
    table = section.table
    section.reject_unknown(("urdf", "description", "joints"))
    if ("urdf" in table) == ("description" in table):
        raise InputError(f"{section.where}: robot: expected one of urdf (a URDF file) or"
                         " description (its text)")
    joints = table.get("joints")
    if joints is not None and not (isinstance(joints, list) and joints and all(
            isinstance(j, str) and j for j in joints) and len(set(joints)) == len(joints)):
        raise section.fail("joints", "a list of distinct joint names")
    if "description" in table:
        if not isinstance(table["description"], str) or not table["description"].strip():
            raise section.fail("description", "the URDF's text")
        robot = Robot(table["description"], tuple(joints) if joints else None, section.where)
    else:
        if not isinstance(table["urdf"], str) or not table["urdf"]:
            raise section.fail("urdf", "the path of a URDF file")
        path = Path(table["urdf"])
        if base is not None and not path.is_absolute():
            path = base / path
        robot = robot_from_file(path, tuple(joints) if joints else None)
    robot.arm(Discretisation())  # refused here, in one line, when the URDF is not an arm
    return robot


def robot_from_file(path: str | Path, joints: tuple[str, ...] | None = None) -> Robot:
    """The arm of the URDF file ``path`` (``--robot FILE --joints a,b``)."""
    return Robot(read_text(path, "a URDF file"), joints, str(path))


def config_from_dict(data: dict, where: str, base: Path | None = None,
                     robot: Robot | None = None) -> GeneratorConfig:
    """Check ``data`` (a parsed TOML document or a manifest's copy) and build the config;
    ``base`` is the folder a [robot] section's path is relative to, ``robot`` one given on
    the command line (it replaces the file's)."""
    root = TableReader(data, where)
    root.reject_unknown(SECTIONS)
    robot = robot or (_robot(root.sub("robot"), base) if "robot" in root.table else None)
    if robot is not None and root.table.get("parameters"):
        raise InputError(f"{where}: parameters: b1..b17 are the A465's (eq. 43); a [robot]"
                         " arm takes its model from its URDF")
    n = 3 if robot is None else robot.arm(Discretisation()).n

    section = root.sub("parameters")
    section.reject_unknown(A465Parameters.names())
    defaults = A465Parameters()
    parameters = A465Parameters(**{name: section.number(name, getattr(defaults, name),
                                                        low=-PARAMETER_BOUND,
                                                        high=PARAMETER_BOUND)
                                   for name in A465Parameters.names()})

    section = root.sub("discretisation")
    section.reject_unknown(("Te", "substeps"))
    discretisation = Discretisation(
        # 0.1 ms to 10 ms: with the scenarios' 3,600 s at most, a run is 10 to 3.6e7 samples
        Te=section.number("Te", Discretisation.Te, low=1e-4, high=0.01),
        substeps=section.integer("substeps", Discretisation.substeps, low=1, high=100))

    filter_options = _filter_options(root.sub("filter"), n)
    config = GeneratorConfig(parameters, discretisation, filter_options,
                             _control_options(root.sub("control"), n), robot)
    if robot is None:
        _check_mass_matrix_invertible(config, where)
    design_hinf(config.control, config.discretisation.Te, where)
    return config


def load_config(path: str | Path | None, robot: Robot | None = None) -> GeneratorConfig:
    """The configuration in ``path``, or the defaults when ``path`` is None; ``robot`` (the
    command line's ``--robot``) replaces the file's [robot]."""
    if path is None:
        return GeneratorConfig(robot=robot) if robot is None else config_from_dict({}, "--robot",
                                                                                   robot=robot)
    return config_from_dict(load_toml(path), str(path), Path(path).parent, robot)


#: The largest magnitude of a parameter b1..b17: a thousand times Table 1's largest (0.77),
#: far beyond any arm the model's form describes, well short of overflowing the C.
PARAMETER_BOUND = 1e3
#: How small D's pivots may get relative to its size before D counts as singular: a smaller
#: one would make ω̇ a millionfold amplification of the torque.
PIVOT_RATIO = 1e-6


def _check_mass_matrix_invertible(config: GeneratorConfig, where: str) -> None:
    """Reject parameters for which D(θ) is singular, or nearly so, at some θ: neither the
    filter's model nor the linearising controller could invert it. The least pivots are exact
    (:func:`model.mass_matrix_least_pivots`), not sampled on a grid."""
    p = config.parameters
    least_d11, least_block = mass_matrix_least_pivots(p)
    size_d11 = abs(p.b1 + p.b5) + abs(p.b2) + abs(p.b4) + abs(p.b6) + abs(p.b7) + 2 * abs(p.b3)
    size_block = (abs(p.b13) + abs(p.b14) + abs(p.b16) + abs(p.b17) + abs(p.b3)) ** 2
    for least, size, what in ((least_d11, size_d11, "D11"),
                              (least_block, size_block, "det of D's lower 2x2 block")):
        if not least > PIVOT_RATIO * size:
            raise InputError(f"{where}: parameters: expected values for which the mass matrix"
                             f" D(θ) is invertible for every θ, got {what} = {least:.3g} at some θ"
                             f" (needs > {PIVOT_RATIO:g} x its size, {size:.3g})")


def _filter_options(section: TableReader, n: int) -> FilterOptions:
    """The [filter] section: every option of :class:`FilterOptions` that declares what it
    accepts (a number in a range, a list of them, a flag or a choice)."""
    section.reject_unknown(FILTER_KEYS)
    values = {}
    for option in dataclasses.fields(FilterOptions):
        spec, name, default = option.metadata, option.name, option.default
        if not spec or name not in section.table:
            continue
        low, high = spec["low"], spec["high"]
        if spec["choices"]:
            values[name] = section.choice(name, default, spec["choices"])
        elif isinstance(default, bool):
            values[name] = section.boolean(name, default)
        elif name == "gate_patience":  # one per measured channel: the arm's size
            values[name] = section.integers(name, FilterOptions.default_gate_patience(n),
                                            size=2 * n, low=low, high=high)
        elif isinstance(default, tuple) and isinstance(default[0], int):
            values[name] = section.integers(name, default, size=spec["size"][0], low=low,
                                            high=high)
        elif isinstance(default, int):
            values[name] = section.integer(name, default, low=int(low), high=int(high))
        elif isinstance(default, tuple):
            values[name] = section.vector(name, default, low=low, high=high,
                                          min_size=spec["size"][0], max_size=spec["size"][1])
        else:
            values[name] = section.number(name, default, low=low, high=high,
                                          low_open=spec["low_open"])
    options = FilterOptions(**values)
    if options.beta < options.alpha ** 2:
        raise section.fail("beta", f"a finite number >= alpha² = {options.alpha ** 2:g} (the"
                           " reordered covariance sum stays positive semidefinite)")
    return options


def _control_options(section: TableReader, n: int) -> ControlOptions:
    d = ControlOptions()
    section.reject_unknown([f.name for f in dataclasses.fields(ControlOptions)])
    # [1e-6, 1e6] holds every useful gain, weight and rate, far from 0 and from overflow
    positive = {name: section.number(name, getattr(d, name), low=1e-6, high=1e6)
                for name in ("hinf_bandwidth", "hinf_disturbance", "hinf_effort",
                             "hinf_noise_position", "hinf_noise_velocity", "ntsm_beta",
                             "ntsm_gain", "ntsm_boundary", "smc_lambda", "smc_gain",
                             "smc_boundary", "switch_band", "switch_recovery_rate",
                             "rejoin_jump")}
    p = section.integer("ntsm_p", d.ntsm_p, low=1, high=99)
    q = section.integer("ntsm_q", d.ntsm_q, low=1, high=99)
    if p % 2 == 0 or q % 2 == 0 or not 1 < p / q < 2:
        raise InputError(f"{section.where}: control.ntsm_p, control.ntsm_q: expected odd integers"
                         f" with 1 < p/q < 2 (eq. 34), got p = {p}, q = {q}")
    return ControlOptions(
        **positive, ntsm_p=p, ntsm_q=q,
        hinf_peak=section.number("hinf_peak", d.hinf_peak, low=1.0, low_open=True, high=1e3),
        hinf_steady_error=section.number("hinf_steady_error", d.hinf_steady_error, low=0.0,
                                         low_open=True, high=0.5),
        hinf_gamma_margin=section.number("hinf_gamma_margin", d.hinf_gamma_margin, low=1.0,
                                         low_open=True, high=100.0),
        loss_bound=section.number("loss_bound", d.loss_bound, low=0.0, high=0.99),
        ftc_smoothing=section.number("ftc_smoothing", d.ftc_smoothing, low=0.0, high=1.0),
        tau_max=section.vector("tau_max", (TORQUE_LIMIT,) * n, size=n, low=1e-3,
                               high=TORQUE_LIMIT),
        rejoin_time=section.number("rejoin_time", d.rejoin_time, low=0.01, high=60.0))
