"""Run every generated C function beside its CasADi twin on the same inputs.

Inputs are seeded: ``samples`` random points drawn from each input's realistic range (see
:mod:`hrftc_gen.emit.registry`) and every sample of a 10 s closed-loop RK4 trajectory of the arm
(:func:`reference_trajectory`). The struct API of the controller (``hrftc_init``,
``hrftc_step``) is driven along that trajectory, sample after sample, and compared too. An output element agrees when

    |C − symbolic| ≤ tolerance · max(1, |symbolic|)

and a report row gives, per function, the largest absolute difference, the largest of the
scaled differences |C − symbolic| / max(1, |symbolic|) (the "rel" column), and where the
worst one was. Single-precision C is measured against the largest |symbolic| of each
element's part instead (:func:`single_precision_scales`), and its struct runs step by step.

The input checks are compared too (:func:`check_contract`): every entry point at the edges of
its inputs' accepted ranges and with non-finite values, its status against the one the
contract (:mod:`hrftc_gen.symbolic.contract`) gives. A folder with a source file its
manifest does not list is refused (:func:`check_unedited`).
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import re
import tempfile
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import NamedTuple

import casadi as ca
import numpy as np

from .build import compile_shared_library, default_build_dir, load_library
from .codegen import MANIFEST, STATUSES
from ..symbolic.config import config_from_dict
from ..errors import InputError
from ..symbolic.controller import trajectory_start
from ..symbolic.model import SerialArm
from .registry import Emitted, registry

TOLERANCE = 1e-12


class Precision(NamedTuple):
    """How verify holds the C of one ``hrftc_real`` to the symbolic model."""

    real: type  # numpy type of hrftc_real
    ctype: type  # its ctypes type
    tolerance: float
    #: Differences measured against the largest |value| of their part of an output
    #: (:func:`single_precision_scales`) instead of element by element.
    by_part: bool
    #: The struct API's run restarted each sample from the symbolic state, so that each sample
    #: is one step (a float closed loop is a realisation of its own: within seconds one gate
    #: or jump decision near its bound goes the other way, and the run parts from the double
    #: one's) instead of running free.
    step_by_step: bool


#: single: float's 6e-8 rounding, amplified by the filters' Cholesky factors and solves.
PRECISIONS = {"double": Precision(np.float64, ctypes.c_double, TOLERANCE, False, False),
              "single": Precision(np.float32, ctypes.c_float, 1e-2, True, True)}


@dataclass(frozen=True)
class FunctionReport:
    name: str
    samples: int
    max_abs_diff: float
    max_rel_diff: float
    passed: bool
    worst: str  # where the largest scaled difference was, with both values
    largest_value: float  # the largest |symbolic| output: what the absolute difference is of


@dataclass(frozen=True)
class ContractReport:
    """The C's verdict on inputs at the edges of their accepted ranges against the contract's
    (:func:`check_contract`)."""

    cases: int
    disagreements: tuple[str, ...]  # the first few, each naming the input, value and both verdicts
    disagreeing: int

    @property
    def passed(self) -> bool:
        return self.disagreeing == 0


@dataclass(frozen=True)
class VerifyReport:
    folder: str
    library: str
    tolerance: float
    random_samples: int
    trajectory_samples: int  # samples of the reference run (a filter's own run has one fewer)
    Te: float
    functions: tuple[FunctionReport, ...]
    precision: str = "double"  # of hrftc_real in the folder (PRECISIONS)
    contract: ContractReport | None = None

    @property
    def passed(self) -> bool:
        return (all(f.passed for f in self.functions)
                and (self.contract is None or self.contract.passed))

    def as_dict(self) -> dict:
        data = asdict(self)
        data["passed"] = self.passed
        return data


def reference_trajectory(arm: SerialArm, duration: float = 10.0) -> dict[str, np.ndarray]:
    """Samples of a 10 s RK4 run: the arm tracks sinusoids under PD + bias compensation.

    Losses of 0.3, 0.7 and 0.9 hit actuators 1, 2, 3 at 3, 4 and 6 s (the paper's scenario 1;
    on an arm of more joints the losses repeat, every 0.5 s from 6.5 s), so the trajectory
    covers healthy and faulty dynamics; ``y`` is the state with seeded noise of variance 1e-5
    (the filters' input). Returns each named signal as an array of shape (samples, size).
    """
    Te, n = arm.Te, arm.n
    steps = int(round(duration / Te))
    t = np.arange(steps + 1) * Te
    amplitude = np.resize([1.0, 0.6, 0.8], n)
    frequency = np.resize([0.31, 0.47, 0.23], n)
    losses = np.resize([0.3, 0.7, 0.9], n)
    onsets = np.array([3.0, 4.0, 6.0] + [6.0 + 0.5 * j for j in range(1, n - 2)])[:n]
    phase = 2 * np.pi * np.outer(t, frequency)
    theta_ref = amplitude * np.sin(phase)
    omega_ref = amplitude * 2 * np.pi * frequency * np.cos(phase)
    alpha_ref = -amplitude * (2 * np.pi * frequency) ** 2 * np.sin(phase)
    x = np.full(2 * n, -0.5)
    # PD gains per joint, scaled down on a joint so light that a sample of them would reverse
    # its velocity (Te kd > D_jj: a wrist's 1e-4 kg m² swung ±60 rad/s from one sample to the
    # next); every joint of the A465 is far heavier, and its run is as it was.
    kp, kd = 40.0, 8.0
    scale = np.minimum(1.0, np.diag(np.asarray(arm.mass_matrix(x[:n]))) / (kd * Te))
    kp, kd = kp * scale, kd * scale
    xs, taus, rhos = [], [], []
    for k in range(steps + 1):
        rho = losses * (t[k] >= onsets)
        bias = np.asarray(arm.bias(x[:n], x[n:])).ravel()
        tau = np.clip(bias + kp * (theta_ref[k] - x[:n]) - kd * x[n:], -20, 20)
        xs.append(x), taus.append(tau), rhos.append(rho)
        x = np.asarray(arm.plant_step(x, tau, rho)).ravel()
    xs = np.array(xs)
    noise = np.random.default_rng(20161).normal(0.0, np.sqrt(1e-5), xs.shape)
    return {"x": xs, "theta": xs[:, :n].copy(), "omega": xs[:, n:].copy(),
            "tau": np.array(taus), "rho": np.array(rhos), "y": xs + noise,
            "theta_ref": theta_ref, "omega_ref": omega_ref, "alpha_ref": alpha_ref}


def sample_inputs(entry: Emitted, rng: np.random.Generator, samples: int,
                  trajectory: dict[str, np.ndarray]) -> list[np.ndarray]:
    """Each input as (N, size): random points, then the trajectory's (random where it has none)."""
    f = entry.function
    if entry.along is not None:
        trajectory = entry.along(trajectory)
    count = len(next(iter(trajectory.values())))
    inputs = []
    for i, name in enumerate(f.name_in()):
        random = entry.domain(name).sample(rng, samples)
        along = trajectory[name] if name in trajectory else entry.domain(name).sample(rng, count)
        block = np.vstack([random, along])
        assert block.shape[1] == f.numel_in(i), (entry.name, name)
        inputs.append(np.ascontiguousarray(block))
    return inputs


def evaluate_symbolic(f: ca.Function, inputs: list[np.ndarray]) -> list[np.ndarray]:
    """Evaluate ``f`` on N column-major samples at once (CasADi's map, no Python loop)."""
    n = inputs[0].shape[0]
    args = []
    for i, block in enumerate(inputs):
        rows, cols = f.size_in(i)
        args.append(block.reshape(n, cols, rows).transpose(2, 0, 1).reshape(rows, n * cols))
    outs = f.map(n)(*args)
    outs = outs if isinstance(outs, (list, tuple)) else [outs]
    results = []
    for i, out in enumerate(outs):
        rows, cols = f.size_out(i)
        results.append(np.asarray(out).reshape(rows, n, cols).transpose(1, 2, 0).reshape(n, -1))
    return results


def evaluate_c(library: ctypes.CDLL, f: ca.Function, inputs: list[np.ndarray],
               real: type = np.float64) -> tuple[list[np.ndarray], np.ndarray]:
    """Call ``hrftc_<name>`` once per sample (hrftc_real being ``real``); returns the outputs
    (as float64) and each call's status."""
    entry = getattr(library, "hrftc_" + f.name())
    entry.restype = ctypes.c_int
    entry.argtypes = [ctypes.c_void_p] * (f.n_in() + f.n_out())
    n = inputs[0].shape[0]
    inputs = [np.ascontiguousarray(b, dtype=real) for b in inputs]
    outputs = [np.zeros((n, f.numel_out(i)), dtype=real) for i in range(f.n_out())]
    blocks = inputs + outputs
    bases = [b.ctypes.data for b in blocks]
    strides = [b.strides[0] for b in blocks]
    status = np.empty(n, dtype=int)
    for k in range(n):
        status[k] = entry(*[base + k * stride for base, stride in zip(bases, strides)])
    return [o.astype(np.float64) for o in outputs], status


def single_precision_scales(entry: Emitted, symbolic: list[np.ndarray]) -> list[np.ndarray]:
    """Per output of ``entry``, the magnitude each element's difference is measured against in
    single precision: the largest |symbolic| of its part at that sample, at least 1. A part is
    a whole output (float rounds a matrix entry, a state, relative to what it was computed
    from, not to itself: an entry that nearly cancels carries its neighbours' error), except in
    a state made of named parts: a controller's state by its fields, a filter's memory by the
    filter's own scales (:meth:`FilterStep.memory_scales`)."""
    def normwise(block):
        return np.broadcast_to(np.maximum(1.0, np.abs(block).max(axis=1, keepdims=True)),
                               block.shape)

    scales = []
    for name, block in zip(entry.function.name_out(), symbolic):
        if entry.filter is not None and name == "stats_next":
            scales.append(entry.filter.memory_scales(block))
        elif entry.controller is not None and name == "state_next":
            scale = np.empty_like(block)
            for part, where in entry.controller.offsets().items():
                scale[:, where] = (entry.controller.filter.memory_scales(block[:, where])
                                   if part == "stats" else normwise(block[:, where]))
            scales.append(scale)
        else:
            scales.append(normwise(block))
    return scales


def compare(entry: Emitted, inputs: list[np.ndarray], c_out: list[np.ndarray],
            status: np.ndarray, symbolic: list[np.ndarray], tolerance: float,
            scales: list[np.ndarray] | None = None) -> FunctionReport:
    """``scales`` (per output, per element): what each difference is divided by; by default
    max(1, |symbolic|) element by element."""
    f = entry.function
    n = len(status)
    if np.any(status != 0):
        k = int(np.flatnonzero(status != 0)[0])
        point = ", ".join(f"{name}={np.array2string(block[k], precision=4)}"
                          for name, block in zip(f.name_in(), inputs))
        return FunctionReport(entry.name, n, float("inf"), float("inf"), False,
                              f"sample {k}: status {status[k]} at {point}", float("nan"))
    max_abs, max_rel, worst = 0.0, 0.0, "exact"
    for i, (c, s) in enumerate(zip(c_out, symbolic)):
        diff = np.abs(c - s)
        rel = diff / (np.maximum(1.0, np.abs(s)) if scales is None else scales[i])
        max_abs = max(max_abs, float(diff.max()))
        k, j = np.unravel_index(int(np.argmax(rel)), rel.shape)
        if rel[k, j] > max_rel:
            max_rel = float(rel[k, j])
            worst = f"{f.name_out(i)}[{j}] at sample {k}: C {c[k, j]!r}, symbolic {s[k, j]!r}"
    largest = max(float(np.abs(s).max()) for s in symbolic)
    return FunctionReport(entry.name, n, max_abs, max_rel, max_rel <= tolerance, worst, largest)


def struct_types(step, double: type = ctypes.c_double) -> tuple[type, type]:
    """ctypes twins of the C structs of ``step``'s struct API (``hrftc_state``,
    ``hrftc_output``; ``double`` the ctypes hrftc_real): the named arrays of the layout, then
    the counts of rejections and of recoveries."""
    counts = [("rejections", ctypes.c_ulong), ("resets", ctypes.c_ulong)]
    state = type("State", (ctypes.Structure,),
                 {"_fields_": [(f.name, double * f.size) for f in step.layout] + counts})
    output = type("Output", (ctypes.Structure,),
                  {"_fields_": [(name, double * size) for name, size in step.struct_outputs] + counts})
    return state, output


def verify_struct_api(library: ctypes.CDLL, entry: Emitted, inputs: list[np.ndarray],
                      symbolic: list[np.ndarray], tolerance: float,
                      precision: str = "double") -> FunctionReport:
    """Drive ``hrftc_init`` and ``hrftc_step`` (the struct API over the flat controller step)
    along the reference run and compare every state and output with the symbolic step.

    ``inputs`` and ``symbolic`` are the flat step's inputs and symbolic outputs along that run
    (from :func:`controller_trajectory`, started as ``hrftc_init`` is below)."""
    step = entry.controller
    suffix = step.name.removeprefix("controller_step")
    real, double, _, by_part, step_by_step = PRECISIONS[precision]
    State, Output = struct_types(step, double)
    init, advance = getattr(library, "hrftc_init" + suffix), getattr(library, "hrftc_step" + suffix)
    init.restype = advance.restype = ctypes.c_int
    init.argtypes = [ctypes.c_void_p, ctypes.c_void_p] + [double] * 5 + [ctypes.c_int]
    advance.argtypes = [ctypes.c_void_p] * 6
    steps = len(inputs[0])
    fields = step.offsets().items()
    state, out = State(), Output()
    y0 = np.ascontiguousarray(inputs[1][0], dtype=real)
    status = np.zeros(steps, dtype=int)
    status_init = init(ctypes.byref(state), y0.ctypes.data, *trajectory_start(step), 0)
    c_out = [np.zeros_like(block) for block in symbolic]
    for k in range(steps):
        if status_init != 0:
            status[k] = status_init
            break
        if step_by_step and k > 0:  # from the symbolic state (hrftc_init's own at k = 0)
            for name, where in fields:
                np.ctypeslib.as_array(getattr(state, name))[:] = inputs[0][k, where]
        args = [np.ascontiguousarray(block[k], dtype=real) for block in inputs[1:]]
        status[k] = advance(ctypes.byref(state), *[a.ctypes.data for a in args],
                            ctypes.byref(out))
        c_out[0][k] = np.concatenate([np.ctypeslib.as_array(getattr(state, f.name))
                                      for f in step.layout])
        for i, (name, _) in enumerate(step.struct_outputs):
            c_out[i + 1][k] = np.ctypeslib.as_array(getattr(out, name))
    report = compare(entry, inputs, c_out, status, symbolic, tolerance,
                     single_precision_scales(entry, symbolic) if by_part else None)
    return replace(report, name=f"hrftc_step{suffix}")


STATUS_CODES = {status.macro: status.code for status in STATUSES}
NONFINITE_INPUT = STATUS_CODES["HRFTC_ERR_NONFINITE_INPUT"]
INPUT_RANGE = STATUS_CODES["HRFTC_ERR_INPUT_RANGE"]
#: Disagreements a contract report keeps the text of.
SHOWN_DISAGREEMENTS = 5


def contract_verdict(segments, values: np.ndarray, real: type = np.float64) -> int:
    """What the input contract says of ``values`` (one input, its segments as
    :meth:`Emitted.contract` gives them), as the C's status would: HRFTC_ERR_NONFINITE_INPUT
    for NaN (where NaN is not a missing measurement) or ±Inf, else HRFTC_ERR_INPUT_RANGE for a
    value outside its range, a negative diagonal entry of a covariance or a value that is none
    of the choices, else 0. The bounds are compared in ``hrftc_real``, as the C does."""
    values = np.asarray(values, dtype=real)
    out_of_range, offset = False, 0
    for size, accepted in segments:
        part = values[offset:offset + size]
        offset += size
        nan = np.isnan(part)
        if (nan & ~np.bool_(accepted.nan_is_missing)).any() or np.isinf(part).any():
            return NONFINITE_INPUT
        given = part[~nan]
        out_of_range |= bool(np.any((given < real(accepted.low)) | (given > real(accepted.high))))
        if accepted.square:
            out_of_range |= not bool(np.all(np.diag(part.reshape(accepted.square,
                                                                 accepted.square)) >= 0))
        if accepted.choices:
            out_of_range |= not bool(np.all(np.isin(part, np.array(accepted.choices, real))))
    return INPUT_RANGE if out_of_range else 0


def edge_values(accepted, real: type = np.float64) -> tuple[float, ...]:
    """Values at and just beyond the edges of ``accepted`` in ``hrftc_real``, and non-finite
    ones: what a widened or narrowed check in the C would judge otherwise."""
    low, high = real(accepted.low), real(accepted.high)
    if accepted.choices:
        inside = tuple(real(c) for c in accepted.choices)
        beyond = (real(max(accepted.choices) + 0.5), np.nextafter(inside[0], real(-np.inf)))
    else:
        inside = (low, high)
        beyond = (np.nextafter(low, real(-np.inf)), np.nextafter(high, real(np.inf)))
    return inside + beyond + (real(np.nan), real(np.inf), real(-np.inf))


def contract_cases(entry: Emitted, base: list[np.ndarray], real: type = np.float64):
    """(inputs, expected statuses, descriptions): ``base`` (one accepted sample of every input)
    with one element at a time set to an edge value (:func:`edge_values`), the first and the
    last element of every segment of every input's contract."""
    f = entry.function
    rows, expected, described = [], [], []
    for i, name in enumerate(f.name_in()):
        segments = entry.contract(name)
        offset = 0
        for size, accepted in segments:
            for position in sorted({offset, offset + size - 1}):
                for value in edge_values(accepted, real):
                    inputs = [b.copy() for b in base]
                    inputs[i][position] = value
                    rows.append(inputs)
                    expected.append(contract_verdict(segments, inputs[i], real))
                    described.append(f"{name}[{position}] = {float(value)!r}")
            offset += size
    blocks = [np.array([row[i] for row in rows]) for i in range(f.n_in())]
    return blocks, np.array(expected), described


def check_contract(library: ctypes.CDLL, entries: list[Emitted], bases: dict[str, list],
                   real: type = np.float64) -> ContractReport:
    """Call every entry point at the edges of its inputs' accepted ranges and compare its
    status with the contract's: a refusal must be the contract's (HRFTC_ERR_NONFINITE_INPUT or
    HRFTC_ERR_INPUT_RANGE, the one :func:`contract_verdict` gives), and what the contract
    accepts must not be refused as out of range or non-finite (another status, a numerical
    failure of the maths on such a value, may come)."""
    cases, disagreeing, shown = 0, 0, []
    refusals = (NONFINITE_INPUT, INPUT_RANGE)
    for entry in entries:
        blocks, expected, described = contract_cases(entry, bases[entry.name], real)
        _, status = evaluate_c(library, entry.function, blocks, real)
        wrong = np.where(expected == 0, np.isin(status, refusals), status != expected)
        cases += len(expected)
        disagreeing += int(wrong.sum())
        for k in np.flatnonzero(wrong)[:SHOWN_DISAGREEMENTS - len(shown)]:
            shown.append(f"hrftc_{entry.name} with {described[k]}: the contract says"
                         f" {int(expected[k])}, the C returned {int(status[k])}")
    return ContractReport(cases, tuple(shown), disagreeing)


def read_manifest(folder: Path) -> dict:
    path = folder / MANIFEST
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{folder}: no {MANIFEST}; expected a folder written by"
                         " `hrftc-gen generate`") from None
    except ValueError as exc:
        raise InputError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("generator") != "hrftc-gen":
        raise InputError(f"{path}: expected a manifest written by hrftc-gen")
    return manifest


#: What a C compiler would read from the folder: a file of these kinds the manifest does not
#: list is refused (it would be compiled into, or included by, the verified library).
SOURCE_SUFFIXES = (".c", ".h", ".inc", ".cc", ".cpp", ".cxx", ".s", ".S")


SIZE_MACRO = re.compile(r"^#define HRFTC_(\w+)_SIZE (\d+)$", re.MULTILINE)


def check_sizes(folder: Path, entries) -> None:
    """Every argument's size in the folder's hrftc.h (HRFTC_<FUNCTION>_<ARGUMENT>_SIZE, a file
    whose bytes the manifest vouches for) is the size of the Function verify builds from the
    manifest's config: a config edited to another arm or size would have verify drive the C
    with arrays of the wrong length."""
    sizes = {name: int(size) for name, size in SIZE_MACRO.findall((folder / "hrftc.h").read_text())}
    for entry in entries:
        f = entry.function
        for i, name in enumerate(f.name_in()):
            key = f"{f.name()}_{name}".upper()
            if sizes.get(key) != f.numel_in(i):
                raise InputError(f"{folder / 'hrftc.h'}: HRFTC_{key}_SIZE is {sizes.get(key)},"
                                 f" the manifest's config makes it {f.numel_in(i)}: the config"
                                 " is not the one the C was generated from")


def check_unedited(folder: Path, manifest: dict) -> None:
    """Every file the manifest lists is there with the bytes it was generated with, and no
    source it does not list sits beside them: C edited or added by hand is refused before it
    is compiled (build products such as *.o may sit beside it)."""
    files = manifest.get("files")
    if not isinstance(files, dict) or not files:
        raise InputError(f"{folder / MANIFEST}: lists no files; regenerate with `hrftc-gen generate`")
    for path in sorted(folder.iterdir()):
        if path.suffix in SOURCE_SUFFIXES and path.name not in files:
            raise InputError(f"{path}: a source file {MANIFEST} does not list (it would be"
                             " built into the library verify checks); expected only the"
                             " generated files: remove it or regenerate the folder")
    for name, digest in sorted(files.items()):
        path = folder / name
        try:
            actual = hashlib.sha256(path.read_bytes()).hexdigest()
        except FileNotFoundError:
            raise InputError(f"{path}: missing (listed in {MANIFEST}); regenerate with"
                             " `hrftc-gen generate`") from None
        except OSError as exc:
            raise InputError(f"{path}: cannot read it ({exc.strerror})") from None
        if actual != digest:
            raise InputError(f"{path}: edited since it was generated (its sha256 differs from"
                             f" {MANIFEST}'s); regenerate with `hrftc-gen generate`")


def verify_folder(folder: str | Path, samples: int = 1000, seed: int = 0,
                  tolerance: float | None = None, build_dir: str | Path | None = None,
                  trajectory_duration: float = 10.0) -> VerifyReport:
    """Compile ``folder``, then compare every registered Function with its generated C (in
    the folder's precision: single-precision C is held to that precision's tolerance, against
    the symbolic model evaluated on the same, rounded, inputs)."""
    folder = Path(folder)
    manifest = read_manifest(folder)
    check_unedited(folder, manifest)
    precision = manifest.get("precision", "double")
    if precision not in PRECISIONS:
        raise InputError(f"{folder / MANIFEST}: precision {precision!r}: expected one of"
                         f" {', '.join(PRECISIONS)}")
    real, _, default_tolerance, by_part, _ = PRECISIONS[precision]
    tolerance = default_tolerance if tolerance is None else tolerance
    config = config_from_dict(manifest.get("config", {}), f"{folder / MANIFEST}: config")
    if config.sha256() != manifest.get("config_sha256"):
        raise InputError(f"{folder / MANIFEST}: its config does not hash to its config_sha256"
                         " (edited by hand?); regenerate with `hrftc-gen generate`")
    entries = registry(config)
    listed = [f.get("name") for f in manifest.get("functions", [])]
    if listed != [e.name for e in entries]:
        raise InputError(f"{folder / MANIFEST}: lists functions {listed}, this hrftc-gen emits"
                         f" {[e.name for e in entries]}; regenerate with `hrftc-gen generate`")
    check_sizes(folder, entries)
    with tempfile.TemporaryDirectory(prefix="hrftc-verify-") as scratch:
        # The entry points verify compares; the host-only batch engine is tested on its own.
        path = compile_shared_library(folder, build_dir or default_build_dir() or scratch,
                                      batch=False)
        library = load_library(path)
        trajectory = reference_trajectory(config.plant(), trajectory_duration)
        rng = np.random.default_rng(seed)
        rows, bases = [], {}
        for entry in entries:
            inputs = [b.astype(real).astype(np.float64)
                      for b in sample_inputs(entry, rng, samples, trajectory)]
            bases[entry.name] = [b[samples] for b in inputs]  # the run's first: accepted
            c_out, status = evaluate_c(library, entry.function, inputs, real)
            symbolic = evaluate_symbolic(entry.function, inputs)
            rows.append(compare(entry, inputs, c_out, status, symbolic, tolerance,
                                single_precision_scales(entry, symbolic) if by_part else None))
            if entry.controller is not None:  # the rows after the random ones: the run
                rows.append(verify_struct_api(library, entry, [b[samples:] for b in inputs],
                                              [b[samples:] for b in symbolic], tolerance,
                                              precision))
        contract = check_contract(library, entries, bases, real)
    return VerifyReport(str(folder), path.name, tolerance, samples,
                        len(next(iter(trajectory.values()))), config.discretisation.Te,
                        tuple(rows), precision, contract)


def format_report(report: VerifyReport) -> str:
    duration = (report.trajectory_samples - 1) * report.Te
    lines = [f"verify {report.folder}: {report.random_samples} random points and the samples of"
             f" a {duration:g} s trajectory per function,"
             f" pass when |C - symbolic| <= {report.tolerance:g} * max(1, |symbolic|"
             + (" largest in its part" if PRECISIONS[report.precision].by_part else "")
             + (", struct runs step by step)" if PRECISIONS[report.precision].step_by_step
                else ")"),
             f"{'function':<24} {'samples':>8} {'max abs diff':>13} {'of |value| to':>13}"
             f" {'max rel diff':>13}  pass"]
    for row in report.functions:
        lines.append(f"{row.name:<24} {row.samples:>8} {row.max_abs_diff:>13.3e}"
                     f" {row.largest_value:>13.3e} {row.max_rel_diff:>13.3e}"
                     f"  {'yes' if row.passed else 'NO'}")
    failed = [row for row in report.functions if not row.passed]
    for row in failed:
        lines.append(f"mismatch in {row.name}: {row.worst}")
    lines.append(f"{len(failed)} of {len(report.functions)} functions differ" if failed
                 else f"all {len(report.functions)} functions agree")
    if report.contract is not None:
        c = report.contract
        lines.append(f"input contract: {c.cases} calls at the edges of the accepted ranges and"
                     " with non-finite values, "
                     + ("every status the one the contract gives" if c.passed
                        else f"{c.disagreeing} disagree with the contract"))
        lines += [f"contract mismatch: {text}" for text in c.disagreements]
    return "\n".join(lines)
