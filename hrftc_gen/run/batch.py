"""The batch engine: many independent runs advanced by the generated C's own loop
(``hrftc_batch.h``), spread over threads, with no Python between samples.

A run is the arm with its noise and losses around one generated step: a filter step in open
loop (the arm driven by a given torque), or a controller step in closed loop. The noise is drawn
by the caller (numpy, from each run's seed, as the sample-by-sample simulation draws it). Each
step has a call-by-call loop, which gives a sample-by-sample simulation's numbers bit for bit,
and (the controller steps and the joint filters) a vector loop over HRFTC_LANES runs at once,
equal to it to rounding and several times faster for many runs.
"""

from __future__ import annotations

import ctypes
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .backends import CBackend, EvaluationError, SymbolicBackend, compiled_library
from ..emit.build import load_library
from ..emit.codegen import batch_loops as codegen_batch_loops
from ..symbolic.config import GeneratorConfig
from ..emit.registry import registry


@dataclass
class BatchRuns:
    """What a block of runs left: the final states and, per run and sample, the logs."""

    state: np.ndarray      # (runs, S) the step's state after the block
    x: np.ndarray          # (runs, 6) the arm's state after the block
    state_log: np.ndarray  # (runs, samples, S) the step's state after each sample
    out_log: np.ndarray    # (runs, samples, O) the step's other outputs, concatenated
    x_log: np.ndarray      # (runs, samples, 6) the arm's state as measured
    y_log: np.ndarray      # (runs, samples, 6) the measurement
    status: np.ndarray     # (runs,) 0, or the first status a call of the run returned


@dataclass(frozen=True)
class Loop:
    name: str
    kind: str          # "filter" (open loop) or "controller" (closed loop)
    lanes: bool        # has a vector loop (hrftc_batch_<name>_lanes)
    state_size: int
    out_sizes: tuple[tuple[str, int], ...]

    @property
    def out_size(self) -> int:
        return sum(size for _, size in self.out_sizes)

    def split_outputs(self, out_log: np.ndarray) -> dict[str, np.ndarray]:
        parts, start = {}, 0
        for name, size in self.out_sizes:
            parts[name] = out_log[..., start:start + size]
            start += size
        return parts


def batch_loops(config: GeneratorConfig) -> dict[str, Loop]:
    """The loops of the batch engine by step name, as the generated C declares them."""
    return {loop["name"]: Loop(loop["name"], loop["kind"], loop["lanes"], loop["state_size"],
                               tuple((p["name"], p["size"]) for p in loop["out_parts"]))
            for loop in codegen_batch_loops(registry(config))}


def _pointer(array: np.ndarray | None):
    return None if array is None else array.ctypes.data


class BatchEngine:
    """The batch loops of the compiled generated C (the same library the C backend loads)."""

    def __init__(self, config: GeneratorConfig, library: Path | None = None,
                 threads: int | None = None):
        library = library or compiled_library(config)
        self.library = load_library(library)
        self.backend = CBackend(config, library)  # single calls: init, feed-forward torques
        self.threads = threads or os.cpu_count() or 1
        self.joints = config.n_joints
        self.loops = batch_loops(config)
        for name, loop in self.loops.items():
            for suffix in ("", "_lanes") if loop.lanes else ("",):
                c_function = getattr(self.library, f"hrftc_batch_{name}{suffix}")
                c_function.restype = ctypes.c_int
                c_function.argtypes = ([ctypes.c_long, ctypes.c_long, ctypes.c_int]
                                       + [ctypes.c_void_p] * 3 + [ctypes.c_long]
                                       + [ctypes.c_void_p] * 8)

    def run(self, name: str, state: np.ndarray, x: np.ndarray, drive: np.ndarray,
            rho: np.ndarray, w: np.ndarray, v: np.ndarray, *, logs: bool = True,
            state_log: bool = True, lanes: bool = False) -> BatchRuns:
        """Advance ``state`` (runs, S) and the arm ``x`` (runs, 6) over ``drive`` (samples, d),
        shared, or (runs, samples, d), one per run, with losses ``rho`` (runs, samples, 3),
        scaled process and measurement noise ``w``, ``v`` (runs, samples, 6; in ``v``, NaN is
        a dropout and +Inf a stuck sensor); see hrftc_batch.h for the order within a sample.
        ``logs``: keep the per-sample logs (``state_log``: the step's state among them, the
        largest). ``lanes``: the vector loop where the step has one (many runs: several times
        faster, equal to the call-by-call loop to rounding), else call by call (the
        sample-by-sample bits)."""
        loop = self.loops[name]
        runs, samples = rho.shape[0], rho.shape[1]
        nj = self.joints
        nx = 2 * nj
        state = np.array(state, dtype=float, order="C").reshape(runs, loop.state_size)
        x = np.array(x, dtype=float, order="C").reshape(runs, nx)
        inputs = [np.ascontiguousarray(a, dtype=float) for a in (drive, rho, w, v)]
        drive_shape = (samples, 3 * nj if loop.kind == "controller" else nj)
        drive_runs = runs if inputs[0].ndim == 3 else 1
        expected = [drive_shape if drive_runs == 1 else (runs,) + drive_shape,
                    (runs, samples, nj), (runs, samples, nx), (runs, samples, nx)]
        for array, shape, what in zip(inputs, expected, ("drive", "rho", "w", "v")):
            if array.shape != shape:
                raise ValueError(f"hrftc_batch_{name}: {what} of shape {array.shape},"
                                 f" expected {shape}")
        shape = (runs, samples)
        def log(width):  # NaN where a run that stopped wrote nothing
            return np.full(shape + (width,), np.nan) if logs else None

        state_log = log(loop.state_size) if state_log else None
        out_log, x_log, y_log = log(loop.out_size), log(nx), log(nx)
        status = np.zeros(runs, dtype=np.intc)
        suffix = "_lanes" if lanes and loop.lanes else ""
        code = getattr(self.library, f"hrftc_batch_{name}{suffix}")(
            runs, samples, self.threads, _pointer(state), _pointer(x), _pointer(inputs[0]),
            drive_runs, *[_pointer(a) for a in inputs[1:]], _pointer(state_log), _pointer(out_log),
            _pointer(x_log), _pointer(y_log), _pointer(status))
        if code != 0:
            raise EvaluationError(f"hrftc_batch_{name} returned status {code}")
        return BatchRuns(state, x, state_log, out_log, x_log, y_log, status)


def simulation_engine(kind: str, config: GeneratorConfig) -> BatchEngine | SymbolicBackend:
    """What a simulation runs on: the batch engine's C loop for "c" (sample-by-sample C calls
    where a scenario's sensor glitches need Python), the CasADi Functions for "symbolic"."""
    if kind == "c":
        return BatchEngine(config)
    if kind == "symbolic":
        return SymbolicBackend(config)
    raise ValueError(f"unknown backend {kind!r}")
