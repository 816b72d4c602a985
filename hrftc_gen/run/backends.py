"""Evaluate registered Functions one call at a time: symbolically (CasADi) or in the generated C.

Both backends take and return plain numpy arrays (matrices column-major, flattened), so a
simulation is one loop whatever runs it, and the two can be compared sample by sample.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
from pathlib import Path

import casadi as ca
import numpy as np

from ..emit.build import compile_shared_library, default_build_dir, load_library
from ..emit.codegen import render
from ..symbolic.config import GeneratorConfig
from ..errors import HrftcError
from ..files import replace_folder
from ..emit.registry import registry


class EvaluationError(HrftcError):
    """A generated entry point returned a non-zero status."""


class SymbolicBackend:
    """Calls the CasADi Functions of the registry."""

    name = "symbolic"

    def __init__(self, config: GeneratorConfig):
        self.functions = {e.name: e.function for e in registry(config)}

    def evaluate(self, name: str, *inputs: np.ndarray) -> list[np.ndarray]:
        f = self.functions[name]
        outputs = f.call([ca.DM(np.reshape(v, f.size_in(i), order="F"))
                          for i, v in enumerate(inputs)])
        return [np.asarray(out).ravel(order="F") for out in outputs]


def _cache_dir() -> Path:
    base = default_build_dir()
    if base is None:
        root = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        base = Path(root) / "hrftc-gen"
    return base


def rendered_folder(config: GeneratorConfig) -> Path:
    """The generated C for ``config`` in the build cache (a folder keyed by the sources' hash)."""
    files = render(config)
    digest = hashlib.sha256(b"".join(name.encode() + b"\0" + data for name, data in files.items()))
    source_dir = _cache_dir() / f"src-{digest.hexdigest()[:16]}"
    if not (source_dir / "manifest.json").exists():
        replace_folder(files, source_dir, lambda _: True, "a build cache folder")
    return source_dir


def compiled_library(config: GeneratorConfig) -> Path:
    """The generated C for ``config``, compiled (kept in the build cache)."""
    return compile_shared_library(rendered_folder(config), _cache_dir())


class CBackend:
    """Calls ``hrftc_<name>`` of the compiled generated C through ctypes."""

    name = "c"

    def __init__(self, config: GeneratorConfig, library: Path | None = None,
                 real: type = np.float64):
        self.library = load_library(library or compiled_library(config))
        self.real = real  # numpy type of the library's hrftc_real (float32: --precision single)
        self.entries = {}
        for entry in registry(config):
            f = entry.function
            c_function = getattr(self.library, "hrftc_" + entry.name)
            c_function.restype = ctypes.c_int
            c_function.argtypes = [ctypes.c_void_p] * (f.n_in() + f.n_out())
            self.entries[entry.name] = (c_function, [f.numel_in(i) for i in range(f.n_in())],
                                        [f.numel_out(i) for i in range(f.n_out())])

    def evaluate(self, name: str, *inputs: np.ndarray) -> list[np.ndarray]:
        c_function, sizes_in, sizes_out = self.entries[name]
        args = [np.ascontiguousarray(v, dtype=self.real).ravel() for v in inputs]
        for arg, size in zip(args, sizes_in):
            if arg.size != size:
                raise ValueError(f"hrftc_{name}: input of size {arg.size}, expected {size}")
        outputs = [np.empty(size, dtype=self.real) for size in sizes_out]
        status = c_function(*[a.ctypes.data for a in args], *[o.ctypes.data for o in outputs])
        if status != 0:
            raise EvaluationError(f"hrftc_{name} returned status {status}")
        return [o.astype(np.float64) for o in outputs]


def engine_for(kind: str, config: GeneratorConfig) -> SymbolicBackend | CBackend:
    """The backend called ``kind`` ("c" or "symbolic") for ``config``."""
    if kind == "symbolic":
        return SymbolicBackend(config)
    if kind == "c":
        return CBackend(config)
    raise ValueError(f"unknown backend {kind!r}")
