"""Emit the C of every registered Function: CasADi writes the maths, jinja2 the glue.

The output folder (``generated/`` by default) holds, for each registry group ``G``:

- ``hrftc_G_casadi.inc``: CasADi's CodeGenerator output for the group's Functions, named
  ``hrftc_casadi_<name>`` (CasADi's calling convention);
- ``hrftc_G.c``: the public entry points ``hrftc_<name>`` that check their arguments and
  call the maths (rendered from ``templates/hrftc_group.c.j2``);

and once: ``hrftc.h`` (the public API), ``hrftc_internal.h``, ``hrftc_common.c``,
``hrftc_step.c`` (the struct API ``hrftc_init``/``hrftc_step`` over the flat controller
steps), ``example_main.c``, ``fuzz_main.c`` (the sanitized fuzz driver of ``make fuzz``),
``bench_main.c`` (``make bench``), the host-only batch engine (``hrftc_batch.h``,
``batch_engine.c`` and the lanes it runs, ``hrftc_lanes.inc``), ``Makefile``,
``CMakeLists.txt`` and ``manifest.json``
(generator and CasADi versions, the resolved configuration and its hash, the H∞ design's
provenance and matrices, the controller state's layout, the templates' hash, every file's
hash). Nothing depends on the time or the machine, so generating twice gives the same bytes.
"""

from __future__ import annotations

import hashlib
import importlib.resources
import json
import os
import re
import tempfile
from dataclasses import dataclass
from importlib.resources.abc import Traversable
from pathlib import Path

import casadi as ca
import jinja2

from .. import __version__
from ..symbolic.config import GeneratorConfig
from ..symbolic.control import LAWS
from ..symbolic.controller import CONTRADICTED, struct_outputs
from ..symbolic.estimation import VARIANTS
from ..errors import InputError
from ..files import check_replaceable, replace_folder
from .registry import Emitted, registry
from .sx_emit import LANE_TANH, lanes_c_source

MANIFEST = "manifest.json"
MATHS_PREFIX = "hrftc_casadi_"


@dataclass(frozen=True)
class Status:
    macro: str
    code: int
    doc: str


#: The status codes every entry point may return besides HRFTC_OK (0).
STATUSES = (
    Status("HRFTC_ERR_NULL_POINTER", -1, "a pointer argument is NULL"),
    Status("HRFTC_ERR_NONFINITE_INPUT", -2, "an input holds NaN or Inf"),
    Status("HRFTC_ERR_NONFINITE_OUTPUT", -3, "the result would hold NaN or Inf"),
    Status("HRFTC_ERR_EVALUATION", -4, "the generated maths reported a failure"),
    Status("HRFTC_ERR_INVALID_SETTING", -5, "a setting is outside its range"),
    Status("HRFTC_ERR_INPUT_RANGE", -6, "an input is outside its accepted range"),
    Status("HRFTC_RECOVERED", 1,
           "hrftc_step found its state unusable, re-initialised it from the measurement and ran"),
)


def _c_real(value: float) -> str:
    """A double literal C reads back to the same value."""
    text = repr(float(value))
    return text if any(c in text for c in ".en") else text + ".0"


def input_checks(entry: Emitted, name: str) -> tuple[list[dict], str]:
    """The C checks of input ``name`` (one per segment of its contract) and their description
    for the header."""
    checks, words, start = [], [], 0
    segments = entry.contract(name)
    for size, accepted in segments:
        checks.append({"offset": start, "size": size, "low": _c_real(accepted.low),
                       "high": _c_real(accepted.high),
                       "nan_is_missing": int(accepted.nan_is_missing), "square": accepted.square,
                       "choices": [_c_real(c) for c in accepted.choices],
                       "loss": int(accepted.kind == "loss")})
        where = f"[{start}:{start + size}] " if len(segments) > 1 else ""
        words.append(where + accepted.describe())
        start += size
    return checks, "; ".join(words)


def template_root() -> Traversable:
    """The templates: shipped in the package when installed, ``templates/`` in a checkout."""
    try:
        return importlib.resources.files("hrftc_gen.templates")
    except ModuleNotFoundError:  # running from a source folder that was not installed
        return Path(__file__).resolve().parents[2] / "templates"


def template_files() -> dict[str, str]:
    return {entry.name: entry.read_text(encoding="utf-8")
            for entry in sorted(template_root().iterdir(), key=lambda e: e.name)
            if entry.name.endswith(".j2")}


def template_environment(templates: dict[str, str]) -> jinja2.Environment:
    """jinja2 as every template is written for: strict, no autoescape, block tags that leave
    no blank lines."""
    return jinja2.Environment(loader=jinja2.DictLoader(templates), undefined=jinja2.StrictUndefined,
                              trim_blocks=True, lstrip_blocks=True, keep_trailing_newline=True,
                              autoescape=False)


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def templates_sha256(templates: dict[str, str]) -> str:
    digest = hashlib.sha256()
    for name, text in sorted(templates.items()):
        digest.update(name.encode() + b"\0" + text.encode() + b"\0")
    return digest.hexdigest()


def maths_function(entry: Emitted) -> ca.Function:
    """The registered Function under its C name in CasADi's calling convention.

    An SX Function (the model's, a filter step) is the same expression graph under the new
    name: a wrapper that called it would copy every output once more, ≈ 7 % of a filter
    step. A controller step's call of its filter is emitted as a dependency of its own. Other
    Functions are wrapped, calling the registered one."""
    f = entry.function
    inputs = f.sx_in() if f.is_a("SXFunction") else f.mx_in()
    return ca.Function(MATHS_PREFIX + f.name(), inputs, f.call(inputs), f.name_in(), f.name_out())


def _shape(rows: int, cols: int) -> str:
    return f"[{rows}]" if cols == 1 else f"[{rows}x{cols}] column-major"


def function_spec(entry: Emitted) -> dict:
    """What the templates need of one Function, as plain values."""
    f = entry.function
    maths = maths_function(entry)  # the work arrays are the emitted wrapper's
    def io(names, sizes):
        return [{"name": name, "size": rows * cols, "shape": _shape(rows, cols)}
                for name, (rows, cols) in zip(names, sizes)]
    inputs = io(f.name_in(), [f.size_in(i) for i in range(f.n_in())])
    for arg in inputs:
        arg["checks"], arg["accepts"] = input_checks(entry, arg["name"])
    return {
        "name": f.name(),
        "summary": entry.summary,
        "maths_symbol": MATHS_PREFIX + f.name(),
        "inputs": inputs,
        "outputs": io(f.name_out(), [f.size_out(i) for i in range(f.n_out())]),
        # C99 has no zero-length arrays.
        "sz_arg": max(1, maths.sz_arg()), "sz_res": max(1, maths.sz_res()),
        "sz_iw": max(1, maths.sz_iw()), "sz_w": max(1, maths.sz_w()),
    }


def controller_api(entries: tuple[Emitted, ...]) -> list[dict]:
    """What the templates need of each controller step's struct API (``hrftc_step`` & co)."""
    api = []
    for entry in entries:
        step = entry.controller
        if step is None:
            continue
        suffix = step.name.removeprefix("controller_step")  # "" or "_jukf"
        variant = step.filter.name.removesuffix("_step")
        api.append({
            "variant": variant.upper(), "suffix": suffix,
            "state_type": f"hrftc{suffix}_state", "output_type": f"hrftc{suffix}_output",
            "init": f"hrftc_init{suffix}", "step": f"hrftc_step{suffix}",
            "flat_init": f"hrftc_{step.init_name}", "flat_step": f"hrftc_{step.name}",
            "flat_hold": f"hrftc_{step.hold_name}",
            "flat_recover": f"hrftc_{step.recover_name}",
            "contradicted": {part: _c_real(value) for part, value in CONTRADICTED.items()},
            "start_ranges": [spec.describe() for _, spec in step.field_contracts["start"]],
            "state_size": step.size,
            "state_checks": input_checks(entry, "state")[0],
            "input_checks": [{"name": name, "checks": input_checks(entry, name)[0]}
                             for name in entry.function.name_in()[1:]],
            "settings": [{"offset": step.offsets()[name].start, "size": field.size}
                         for name in step.SETTINGS
                         for field in step.layout if field.name == name],
            "fields": [{"name": f.name, "size": f.size, "doc": f.doc,
                        "offset": step.offsets()[f.name].start} for f in step.layout],
            "outputs": [{"name": n, "size": size} for n, size in struct_outputs(step.nj)],
        })
    return api


def _parts(names: list[str], sizes: list[int]) -> list[dict]:
    """Each argument's offset in the flat array that holds them one after another."""
    parts, offset = [], 0
    for name, size in zip(names, sizes):
        parts.append({"name": name, "size": size, "offset": offset})
        offset += size
    return parts


FILTER_STATE_INPUTS = 6  # x_hat, P, Q_hat, R_hat, stats, k: what a filter step hands on


def batch_kind(entry: Emitted) -> str | None:
    """The batch engine's loop around ``entry``: "filter" (the arm in open loop), "controller"
    (closed loop), or None; with the number of inputs (and outputs) that are the step's state."""
    if entry.controller is not None:
        return "controller"
    if entry.name.removesuffix("_step") in VARIANTS and entry.name.endswith("_step"):
        return "filter"
    return None


def has_lanes(entry: Emitted) -> bool:
    """Whether the batch engine has a vector loop for ``entry``: the controller steps and the
    filters a closed loop can run (the others run call by call)."""
    kind = batch_kind(entry)
    return kind == "controller" or (kind == "filter"
                                    and VARIANTS[entry.name.removesuffix("_step")].joint)


def state_inputs(kind: str) -> int:
    return 1 if kind == "controller" else FILTER_STATE_INPUTS


def batch_loops(entries: tuple[Emitted, ...]) -> list[dict]:
    """The batch engine's loops, as its templates and :mod:`hrftc_gen.run.batch` read them: one per
    filter step (the arm in open loop) and one per controller step (closed loop), with the
    step's state and other outputs laid out flat."""
    loops = []
    for entry in entries:
        f, kind = entry.function, batch_kind(entry)
        if kind is None:
            continue
        count = state_inputs(kind)
        state_parts = _parts(f.name_in()[:count], [f.numel_in(i) for i in range(count)])
        out_parts = _parts(f.name_out()[count:], [f.numel_out(i) for i in range(count, f.n_out())])
        if kind == "controller":
            drive, summary = 3 * entry.joints, f"closed loops around hrftc_{entry.name}"
        else:
            drive, summary = entry.joints, f"hrftc_{entry.name} on the arm in open loop"
        loops.append({"name": entry.name, "kind": kind, "step": f"hrftc_{entry.name}",
                      "lanes": has_lanes(entry),
                      "summary": summary, "drive_size": drive,
                      "state_parts": state_parts, "out_parts": out_parts,
                      "state_size": sum(p["size"] for p in state_parts),
                      "out_size": sum(p["size"] for p in out_parts),
                      "out_names": [p["name"] for p in out_parts]})
    return loops


def lanes_source(entries: tuple[Emitted, ...]) -> str:
    """hrftc_lanes.inc: the plant step and every step with a vector loop, over HRFTC_LANES runs
    at once."""
    chosen = [e for e in entries if e.name == "plant_step" or has_lanes(e)]
    header = ("/* The batch engine's lane functions (hrftc_gen.emit.sx_emit): CasADi's"
              " instruction list of each step,\n * every instruction over HRFTC_LANES runs;"
              " included by batch_engine.c only. */\n")
    return header + "\n".join(lanes_c_source(e.function, f"hrftc_lanes_{e.name}") for e in chosen)


def _casadi_source(group: str, entries: list[Emitted], precision: str) -> str:
    """CasADi's C for the group's Functions (written to a scratch folder, read back); in single
    precision its libm calls are their float versions (:data:`FLOAT_MATHS`)."""
    name = f"hrftc_{group}_casadi"
    generator = ca.CodeGenerator(f"{name}.inc", {"with_header": False, "casadi_real": "hrftc_real",
                                                  "with_export": False})
    for entry in entries:
        generator.add(maths_function(entry))
    with tempfile.TemporaryDirectory(prefix="hrftc-casadi-") as scratch:
        path = generator.generate(scratch + os.sep)
        source = Path(path).read_text(encoding="utf-8")
    for call, inline in INLINE_MIN_MAX.items():
        if call in source:
            assert source.count(call) == 1, f"CasADi's {call!r} is no longer one helper"
            source = source.replace(call, inline)
    if precision == "single":
        source = FLOAT_MATHS.sub(r"\1f(", source)
    return source


#: The libm calls CasADi writes for its operations. Its C calls the double functions whatever
#: casadi_real is: on a float they convert to double and back, which a Cortex-M4F, whose FPU
#: has no double precision, does in software. (C99's <tgmath.h> would choose the float ones,
#: but newlib's needs complex functions it does not have.)
FLOAT_MATHS = re.compile(r"\b(sin|cos|tan|asin|acos|atan|atan2|sinh|cosh|tanh|asinh|acosh|atanh"
                         r"|exp|expm1|log|log1p|log10|sqrt|cbrt|pow|hypot|fabs|floor|ceil|fmod"
                         r"|erf|erfc|copysign|round|trunc)\(")


#: CasADi's casadi_fmax and casadi_fmin call libm's fmax and fmin, which no compiler inlines
#: (their NaN rule): a call each, about 80 per hrftc_step. The same C99 rule (a NaN operand
#: gives the other) in place, spelled as the lanes engine spells it (sx_emit).
INLINE_MIN_MAX = {"return fmax(x, y);": "return x >= y || y != y ? x : y;",
                  "return fmin(x, y);": "return x <= y || y != y ? x : y;"}


def example_run(config: GeneratorConfig) -> dict:
    """What example_main.c runs, as C literals per joint: the A465 under the paper's Table 2
    (losses 0.3, 0.7, 0.9 from 3, 4, 6 s on its reference); another arm under a loss of 0.5 of
    each actuator in turn, from 3 s a second apart (closer when more than six must fit before
    8 s), on waves of 0.8 rad (0.1 m for a prismatic joint)."""
    if config.robot is None:
        return {"paper": True, "arm": "A465", "fault_time": ["3.0", "4.0", "6.0"],
                "fault_loss": ["0.3", "0.7", "0.9"], "amplitude": ["0.8"] * 3,
                "frequency": ["0.8", "0.6", "0.8"]}
    arm = config.plant()
    n = arm.n
    return {"paper": False, "arm": arm.name,
            "fault_time": [f"{3.0 + j * min(1.0, 5.0 / max(1, n - 1)):.3f}" for j in range(n)],
            "fault_loss": ["0.5"] * n,
            "amplitude": ["0.1" if kind == "prismatic" else "0.8" for kind in arm.joint_kinds],
            "frequency": [("0.8", "0.6")[j % 2] for j in range(n)]}


#: hrftc_real (CasADi's casadi_real) for each --precision.
PRECISIONS = {"double": "double", "single": "float"}


def render(config: GeneratorConfig, precision: str = "double") -> dict[str, bytes]:
    """Every file of the output folder, by name, in memory; ``precision`` "single" makes
    hrftc_real, and so every number of the maths, a float (the fuzz driver, whose oracle
    works in double, is then left out)."""
    if precision not in PRECISIONS:
        raise InputError(f"--precision {precision}: expected one of {', '.join(PRECISIONS)}")
    entries = registry(config)
    groups: dict[str, list[Emitted]] = {}
    for entry in entries:
        groups.setdefault(entry.group, []).append(entry)

    specs = {e.name: function_spec(e) for e in entries}
    templates = template_files()
    env = template_environment(templates)
    sources = [{"source": "hrftc_common.c", "object": "hrftc_common.o",
                "depends": ["hrftc.h", "hrftc_internal.h"]}]
    sources += [{"source": f"hrftc_{g}.c", "object": f"hrftc_{g}.o",
                 "depends": ["hrftc.h", "hrftc_internal.h", f"hrftc_{g}_casadi.inc"]}
                for g in groups]
    sources.append({"source": "hrftc_step.c", "object": "hrftc_step.o",
                    "depends": ["hrftc.h", "hrftc_internal.h"]})
    controllers = controller_api(entries)
    laws = next(e.controller.laws for e in entries if e.controller is not None)
    context = {
        "generator_version": __version__, "casadi_version": ca.__version__,
        "real_type": PRECISIONS[precision], "maths_suffix": "f" if precision == "single" else "",
        "fuzz": precision == "double", "statuses": STATUSES, "n_joints": laws.nj,
        "n_states": 2 * laws.nj,
        "Te": repr(config.discretisation.Te), "functions": list(specs.values()),
        "example": example_run(config),
        "sources": sources, "controllers": controllers,
        "laws": [{"macro": "HRFTC_LAW_" + law.upper().replace("-", "_"), "name": law, "code": i}
                 for i, law in enumerate(LAWS)],
    }

    files: dict[str, str] = {}
    sizes = [arg["size"] for spec in specs.values() for arg in spec["inputs"] + spec["outputs"]]
    context["max_values"] = max(sizes)
    context["max_args"] = max(max(len(spec["inputs"]), len(spec["outputs"])) for spec in specs.values())
    context["batch_loops"] = batch_loops(entries)
    lanes = lanes_source(entries)
    # tanh (a URDF joint's smoothed friction) is declared for the lanes only where one uses it
    context["lanes_tanh"] = LANE_TANH in lanes
    targets = ["hrftc.h", "hrftc_internal.h", "hrftc_common.c", "hrftc_step.c", "hrftc_batch.h",
               "batch_engine.c", "bench_main.c", "example_main.c", "Makefile", "CMakeLists.txt",
               "cortex_m_startup.c", "cortex_m_firmware.c", "cortex_m.ld", "cortex_m_stack.awk"]
    for target in targets + (["fuzz_main.c"] if context["fuzz"] else []):
        files[target] = env.get_template(f"{target}.j2").render(context)
    files["hrftc_lanes.inc"] = (env.from_string('{% import "util.j2" as util with context %}'
                                                '{{ util.do_not_edit() }}\n').render(context)
                                + lanes)
    for group, members in groups.items():
        maths_file = f"hrftc_{group}_casadi.inc"
        files[maths_file] = _casadi_source(group, members, precision)
        files[f"hrftc_{group}.c"] = env.get_template("hrftc_group.c.j2").render(
            context, group=group, maths_file=maths_file,
            functions=[specs[e.name] for e in members])

    encoded = {name: text.encode("utf-8") for name, text in sorted(files.items())}
    manifest = {
        "generator": "hrftc-gen",
        "generator_version": __version__,
        "casadi_version": ca.__version__,
        "precision": precision,
        "config": config.as_dict(),
        "config_sha256": config.sha256(),
        "templates_sha256": templates_sha256(templates),
        "functions": [{"name": e.name, "group": e.group,
                       "inputs": [a["name"] for a in specs[e.name]["inputs"]],
                       "outputs": [a["name"] for a in specs[e.name]["outputs"]]}
                      for e in entries],
        "hinf": laws.hinf.provenance(config.control),
        "controller_state": {c["state_type"]: c["fields"] for c in controllers},
        "files": {name: _sha256(data) for name, data in encoded.items()},
    }
    encoded[MANIFEST] = (json.dumps(manifest, indent=2, sort_keys=True) + "\n").encode("utf-8")
    return encoded


def _is_generated_folder(path: Path) -> bool:
    try:
        manifest = json.loads((path / MANIFEST).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    if not (isinstance(manifest, dict) and manifest.get("generator") == "hrftc-gen"
            and isinstance(manifest.get("files"), dict)):
        return False
    # Only what generate wrote and what its Makefile builds: a file of the user's beside
    # them is never deleted.
    ours = set(manifest["files"]) | {MANIFEST}
    try:
        return all(p.name in ours or p.suffix in BUILD_SUFFIXES or p.name in BUILD_PRODUCTS
                   for p in path.iterdir())
    except OSError:
        return False


#: What `make` leaves in a generated folder (its `clean` rule's list).
BUILD_SUFFIXES = (".o", ".a")
BUILD_PRODUCTS = ("hrftc_example", "hrftc_bench", "hrftc_fuzz", "hrftc_libfuzzer",
                  "cortex-m7", "cortex-m4f", "example_host.txt", "example_cortex-m7.txt",
                  "example_cortex-m4f.txt")


GENERATED_WHAT = (f"hrftc-gen output (with a hrftc-gen {MANIFEST}, and no file beside those"
                  " it lists and their build products)")


def write_folder(files: dict[str, bytes], out_dir: str | Path) -> Path:
    """Replace ``out_dir`` by exactly ``files``, all or nothing (see :func:`replace_folder`)."""
    return replace_folder(files, out_dir, _is_generated_folder, GENERATED_WHAT)


def generate(config: GeneratorConfig, out_dir: str | Path, precision: str = "double") -> Path:
    """Render everything for ``config`` and write it to ``out_dir`` (checked first: rendering
    takes seconds)."""
    check_replaceable(Path(out_dir), _is_generated_folder, GENERATED_WHAT)
    return write_folder(render(config, precision), out_dir)
