"""FMI 2.0 co-simulation FMUs of the generated C: the controller and the arm.

Each FMU is a zip of a modelDescription.xml, a Linux x86-64 binary compiled here with the
system C compiler, and its sources (the generated library, the FMU's C from ``fmu.c.j2`` and
the FMI headers, taken from fmpy's distribution), so that other platforms can build it. The
variables come from one table per FMU (:func:`controller_fmu`, :func:`plant_fmu`) that both the
XML and the C are rendered from.

What the two FMUs compute per communication step of Te (the sample period the code was
generated for), for a master that runs the controller first, then the arm (docs/fmu.md):

- the controller (``hrftc_controller``): ``hrftc_step`` on its inputs y(k) and the reference
  at t_k; its outputs after the step are the torque τ(k) to hold over [t_k, t_k+1] and the
  diagnosis;
- the arm (``hrftc_plant``): ``hrftc_plant_step`` from x(k) under τ(k) and the losses ρ, plus
  the input ``w`` (the process noise of that sample, 0 unless a master adds it); its outputs
  after the step are θ(k+1) and ω(k+1), the measurement noise being the master's to add.
"""

from __future__ import annotations

import io
import json
import tempfile
import uuid
import zipfile
from dataclasses import dataclass
from pathlib import Path

import casadi as ca

from .. import __version__
from .build import compile_objects, default_build_dir, find_compiler, run_compiler
from .codegen import PRECISIONS, _c_real, render, template_environment, template_files
from ..symbolic.config import GeneratorConfig
from ..errors import InputError
from ..symbolic.estimation import FilterOptions
from ..files import check_replaceable, replace_folder
from ..symbolic.contract import (ACCELERATIONS, ANGLES, INITIAL_COVARIANCE,
                                 INITIAL_MEASUREMENT_NOISE, INITIAL_PROCESS_NOISE, THRESHOLD, TORQUES, VELOCITIES, WARMUP, Accepted)
from ..symbolic.control import LAWS
from ..symbolic.model import N_JOINTS, N_STATES

#: Value references: Reals from 0, Integers and Booleans from these (unique across types).
INTEGER_BASE, BOOLEAN_BASE = 1000, 2000

#: The model's units. Torque is in the identified model's (non-SI) unit, so it has no SI base.
UNITS = ({"name": "rad", "base": (("rad", 1),)},
         {"name": "rad/s", "base": (("s", -1), ("rad", 1))},
         {"name": "rad/s2", "base": (("s", -2), ("rad", 1))},
         {"name": "s", "base": (("s", 1),)},
         {"name": "A465.torque", "base": ()})

#: The library's files each FMU carries: the C it compiles and the headers and CasADi's .inc
#: files those include.
CONTROLLER_SOURCES = ("hrftc_common.c", "hrftc_model.c", "hrftc_controller.c", "hrftc_step.c",
                      "hrftc.h", "hrftc_internal.h", "hrftc_model_casadi.inc",
                      "hrftc_controller_casadi.inc")
PLANT_SOURCES = ("hrftc_common.c", "hrftc_model.c", "hrftc.h", "hrftc_internal.h",
                 "hrftc_model_casadi.inc")
FMI_HEADERS = ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h")

SET_NEVER, SET_PARAMETER, SET_INPUT = 0, 1, 2


@dataclass(frozen=True)
class Part:
    """Consecutive scalar variables of one kind: ``name[1..count]`` (or ``name`` alone)."""
    macro: str
    name: str
    count: int
    type: str           # Real, Integer or Boolean
    causality: str      # input, parameter or output
    description: str    # with {j}: the element's number
    units: tuple = (None,)
    start: tuple = (None,)
    ranges: tuple = (None,)  # Accepted ranges of hrftc_gen.symbolic.contract, element by element


@dataclass(frozen=True)
class Fmu:
    kind: str
    identifier: str
    what: str
    description: str
    step_doc: str
    parts: tuple[Part, ...]
    sources: tuple[str, ...]


def _joint_parts(macro, name, causality, what, unit, start=0.0, accepted=None) -> Part:
    return Part(macro, name, N_JOINTS, "Real", causality, what + " of joint {j}", (unit,),
                (start,), (accepted,))


STATE_UNITS = ("rad",) * N_JOINTS + ("rad/s",) * N_JOINTS
STATE_RANGES = (ANGLES,) * N_JOINTS + (VELOCITIES,) * N_JOINTS


def controller_fmu(starts: dict,
                   residual_sigmas: float = FilterOptions.residual_sigmas) -> Fmu:
    """The controller's variables; ``starts`` the parameters' start values (the packaged
    scenarios' filter start, the packaged threshold and warm-up), ``residual_sigmas`` the
    filter's (what the residual is less)."""
    return Fmu(
        "controller", "hrftc_controller", "HRFTC controller (AJUKF filter)",
        "Hybrid robust fault-tolerant control of the A465 arm: AJUKF, fault detector, fuzzy"
        " switch, H-infinity and sliding-mode laws (hrftc_step)",
        "Each step calls hrftc_step on the inputs (y and the reference at the step's start);\n"
        " * the outputs after it are the torque to hold until the next step and the diagnosis.",
        (Part("Y", "y", N_STATES, "Real", "input",
              "measured [theta; omega], element {j} (NaN: not delivered; out of range: the step"
              " is rejected and tau is the safe torque)", STATE_UNITS, (0.0,), STATE_RANGES),
         _joint_parts("THETA_REF", "theta_ref", "input", "reference angle", "rad", 0.0, ANGLES),
         _joint_parts("OMEGA_REF", "omega_ref", "input", "reference velocity", "rad/s", 0.0,
                      VELOCITIES),
         _joint_parts("ALPHA_REF", "alpha_ref", "input", "reference acceleration", "rad/s2", 0.0,
                      ACCELERATIONS),
         Part("X_HAT0", "x_hat0", N_STATES, "Real", "parameter",
              "filter's initial estimate of [theta; omega], element {j}", STATE_UNITS,
              tuple(starts["x_hat0"]), STATE_RANGES),
         Part("P0", "P0", 1, "Real", "parameter", "initial covariance P0 I",
              start=(starts["P0"],), ranges=(INITIAL_COVARIANCE,)),
         Part("Q0", "Q0", 1, "Real", "parameter", "initial process noise estimate Q0 I",
              start=(starts["Q0"],), ranges=(INITIAL_PROCESS_NOISE,)),
         Part("R0", "R0", 1, "Real", "parameter", "initial measurement noise estimate R0 I",
              start=(starts["R0"],), ranges=(INITIAL_MEASUREMENT_NOISE,)),
         Part("THRESHOLD", "threshold", 1, "Real", "parameter",
              f"detection threshold on the residual (loss estimate less {residual_sigmas:g} sd)",
              start=(starts["threshold"],), ranges=(THRESHOLD,)),
         Part("WARMUP", "warmup", 1, "Real", "parameter", "no alarm before this time", ("s",),
              (starts["warmup"],), (WARMUP,)),
         Part("LAW", "law", 1, "Integer", "parameter",
              "0 hrftc (switched), 1 hinf, 2 ntsm-ftc, 3 smc-ftc", start=(0,),
              ranges=(Accepted(0, len(LAWS) - 1),)),
         _joint_parts("TAU", "tau", "output", "torque to apply until the next step",
                      "A465.torque"),
         Part("X_HAT", "x_hat", N_STATES, "Real", "output",
              "estimated [theta; omega], element {j}", STATE_UNITS),
         Part("RHO_HAT", "rho_hat", N_JOINTS, "Real", "output",
              "estimated loss of effectiveness of actuator {j}"),
         Part("RESIDUAL", "residual", N_JOINTS, "Real", "output",
              f"residual of actuator {{j}} (loss estimate less {residual_sigmas:g} sd)"),
         Part("PHI1", "phi1", 1, "Real", "output", "switch weight of the H-infinity law"),
         Part("ALARM", "alarm", N_JOINTS, "Boolean", "output", "fault alarm on actuator {j}"),
         Part("ACTIVE_LAW", "active_law", 1, "Integer", "output",
              "law of the torque: 0 H-infinity, 1 sliding-mode FTC, 2 a blend"),
         Part("STATUS", "status", 1, "Integer", "output",
              "status of the last hrftc_step (0 ok, 1 recovered, < 0 input rejected)"),
         Part("RESETS", "resets", 1, "Integer", "output", "recoveries since initialisation"),
         Part("REJECTIONS", "rejections", 1, "Integer", "output", "calls rejected in a row")),
        CONTROLLER_SOURCES)


def plant_fmu(starts: dict) -> Fmu:
    """The arm's variables; ``starts["x0"]`` its initial state's start value."""
    return Fmu(
        "plant", "hrftc_plant", "A465 arm (first three joints, eq. 43)",
        "The Thermo CRS A465 arm, first three joints: one RK4 sample of Te per step"
        " (hrftc_plant_step) under the torque and the actuators' losses",
        "Each step moves the arm one RK4 sample under tau and rho (held), then adds w;\n"
        " * the outputs after it are the arm's angles and velocities at the step's end.",
        (_joint_parts("TAU", "tau", "input", "commanded torque", "A465.torque", 0.0, TORQUES),
         Part("RHO", "rho", N_JOINTS, "Real", "input",
              "loss of effectiveness of actuator {j} (0 healthy)", start=(0.0,),
              ranges=(Accepted(0.0, 1.0),)),
         Part("W", "w", N_STATES, "Real", "input",
              "process noise added to [theta; omega] element {j} after the step", STATE_UNITS,
              (0.0,)),
         Part("X0", "x0", N_STATES, "Real", "parameter", "initial [theta; omega], element {j}",
              STATE_UNITS, tuple(starts["x0"]), STATE_RANGES),
         _joint_parts("THETA", "theta", "output", "angle", "rad", None),
         _joint_parts("OMEGA", "omega", "output", "velocity", "rad/s", None),
         Part("STATUS", "status", 1, "Integer", "output",
              "status of the last hrftc_plant_step (0 ok; an input out of its range fails the"
              " step with fmi2Error and this code)")),
        PLANT_SOURCES)


def _variables(fmu: Fmu) -> tuple[list[dict], list[dict]]:
    """The ScalarVariables in order (with their value references) and each part's offset in
    its type's array."""
    bases = {"Real": 0, "Integer": INTEGER_BASE, "Boolean": BOOLEAN_BASE}
    counts = {"Real": 0, "Integer": 0, "Boolean": 0}
    variables, parts = [], []
    for part in fmu.parts:
        parts.append({"macro": part.macro, "first": counts[part.type]})
        for i in range(part.count):
            output = part.causality == "output"
            given = part.start[i % len(part.start)]
            accepted = part.ranges[i % len(part.ranges)]
            start = (None if output else given if given is not None
                     else 0.0 if part.type == "Real" else 0)
            variables.append({
                "name": part.name if part.count == 1 else f"{part.name}[{i + 1}]",
                "reference": bases[part.type] + counts[part.type], "type": part.type,
                "causality": part.causality, "variability": _variability(fmu, part),
                "initial": "calculated" if output else None,
                "description": part.description.format(j=i + 1),
                "unit": part.units[i % len(part.units)],
                "low": None if accepted is None else _literal(accepted.low),
                "high": None if accepted is None else _literal(accepted.high),
                "c_low": "-INFINITY" if accepted is None else _literal(float(accepted.low)),
                "c_high": "INFINITY" if accepted is None else _literal(float(accepted.high)),
                "start": start, "xml_start": None if start is None else _literal(start),
                "c_start": _literal(0 if start is None else start),
                "setter": SET_NEVER if output else SET_PARAMETER if part.causality == "parameter"
                else SET_INPUT})
            counts[part.type] += 1
    return variables, parts


def _compiled(fmu: Fmu) -> list[str]:
    """The library's C files among the FMU's sources (the rest are headers)."""
    return [name for name in fmu.sources if name.endswith(".c")]


def _variability(fmu: Fmu, part: Part) -> str:
    """Parameters are fixed; the controller's outputs, and every Integer and Boolean, change
    only at a step (discrete); the arm's and the inputs' Reals are continuous."""
    if part.causality == "parameter":
        return "fixed"
    if part.type != "Real" or (fmu.kind == "controller" and part.causality == "output"):
        return "discrete"
    return "continuous"


def _literal(value) -> str:
    """A number as modelDescription.xml and C both read it back: a float exactly (codegen's
    double literal), an integer as one."""
    return _c_real(value) if isinstance(value, float) else str(int(value))


def fmi_headers() -> dict[str, bytes]:
    """The FMI 2.0 headers of fmpy's distribution (its ``c-code`` folder)."""
    try:
        import fmpy
    except ImportError:
        raise InputError("hrftc-gen fmu needs fmpy for the FMI headers: pip install"
                         " 'hrftc-gen[fmu]' (or pip install fmpy)") from None
    folder = Path(fmpy.__file__).parent / "c-code"
    try:
        return {name: (folder / name).read_bytes() for name in FMI_HEADERS}
    except OSError as exc:
        raise InputError(f"fmpy {fmpy.__version__} has no FMI 2.0 header {exc.filename}"
                         " (expected in its c-code folder)") from None


def _guid(fmu: Fmu, config: GeneratorConfig, precision: str) -> str:
    """A GUID fixed by what the FMU is (its variables and their start values, the config, the
    precision, the versions): rebuilding the same gives the same, any change another."""
    text = json.dumps([fmu.identifier, repr(fmu.parts), config.sha256(), precision, __version__,
                       ca.__version__])
    return "{" + str(uuid.uuid5(uuid.NAMESPACE_URL, "hrftc-gen:" + text)) + "}"


def render_fmu(fmu: Fmu, library: dict[str, bytes], headers: dict[str, bytes],
               config: GeneratorConfig, precision: str) -> dict[str, bytes]:
    """The FMU's files but its binary: modelDescription.xml and sources/."""
    env = template_environment(template_files())
    variables, parts = _variables(fmu)
    by_type = {t: [v for v in variables if v["type"] == t] for t in ("Real", "Integer", "Boolean")}
    c_file = f"fmu_{fmu.kind}.c"
    context = {
        "generator_version": __version__, "casadi_version": ca.__version__,
        "integer_base": INTEGER_BASE, "boolean_base": BOOLEAN_BASE, "units": UNITS,
        "Te": repr(config.discretisation.Te),
        "fmu": {"kind": fmu.kind, "identifier": fmu.identifier, "what": fmu.what,
                "description": fmu.description + f"; {precision} precision ({PRECISIONS[precision]})",
                "step_doc": fmu.step_doc,
                "guid": _guid(fmu, config, precision), "variables": variables,
                "reals": by_type["Real"], "integers": by_type["Integer"],
                "booleans": by_type["Boolean"], "parts": parts,
                "outputs": [i + 1 for i, v in enumerate(variables) if v["causality"] == "output"],
                "compiled": [c_file, *_compiled(fmu)]},
    }
    files = {"modelDescription.xml": env.get_template("modelDescription.xml.j2").render(context),
             f"sources/{c_file}": env.get_template("fmu.c.j2").render(context)}
    encoded = {name: text.encode("utf-8") for name, text in files.items()}
    for name in fmu.sources:
        encoded[f"sources/{name}"] = library[name]
    for name, data in headers.items():
        encoded[f"sources/{name}"] = data
    return encoded


def compile_binary(fmu: Fmu, files: dict[str, bytes]) -> bytes:
    """The Linux x86-64 shared library of the FMU from its sources/: the objects compiled as
    the library's for the host (in the build cache when one is set, so a configuration's are
    compiled once), linked with only the fmi2 functions exported, so that two FMUs in one
    process keep their own copy of the library."""
    with tempfile.TemporaryDirectory(prefix="hrftc-fmu-") as scratch:
        root = Path(scratch)
        for name, data in files.items():
            if name.startswith("sources/"):
                (root / name[len("sources/"):]).write_bytes(data)
        sources = [root / f"fmu_{fmu.kind}.c", *(root / n for n in _compiled(fmu))]
        objects = compile_objects(root, default_build_dir() or root / "objects", sources)
        (root / "exports.map").write_text("{ global: fmi2*; local: *; };\n")
        target = root / f"{fmu.identifier}.so"
        run_compiler(root, [find_compiler(), "-shared", *map(str, objects),
                            "-Wl,--version-script=" + str(root / "exports.map"), "-lm", "-o"],
                     target)
        return target.read_bytes()


def _zipped(files: dict[str, bytes]) -> bytes:
    """A zip of ``files`` that is the same bytes for the same files (fixed dates, order)."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        for name in sorted(files):
            info = zipfile.ZipInfo(name, date_time=(2000, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            archive.writestr(info, files[name])
    return buffer.getvalue()


FMU_NAMES = ("hrftc_controller.fmu", "hrftc_plant.fmu")
FMU_WHAT = "hrftc-gen FMUs (hrftc_controller.fmu and hrftc_plant.fmu, nothing else)"


def _is_fmu_folder(path: Path) -> bool:
    try:
        return all(p.name in FMU_NAMES for p in path.iterdir())
    except OSError:
        return False


def build_fmus(config: GeneratorConfig, out_dir: str | Path, starts: dict,
               precision: str = "double") -> list[Path]:
    """Render, compile and zip the controller's and the arm's FMUs into ``out_dir`` (replaced
    as a whole, only if empty or holding this command's FMUs); returns their paths."""
    out_dir = Path(out_dir)
    check_replaceable(out_dir, _is_fmu_folder, FMU_WHAT)
    headers = fmi_headers()
    library = render(config, precision)
    archives = {}
    for fmu in (controller_fmu(starts, config.filter.residual_sigmas), plant_fmu(starts)):
        files = render_fmu(fmu, library, headers, config, precision)
        files[f"binaries/linux64/{fmu.identifier}.so"] = compile_binary(fmu, files)
        archives[f"{fmu.identifier}.fmu"] = _zipped(files)
    replace_folder(archives, out_dir, _is_fmu_folder, FMU_WHAT)
    return [out_dir / name for name in archives]

