"""Compile a generated folder with the system C compiler into a shared library for the host.

The library's file name carries a hash of its sources and flags: a process that loads a
second library under a name it has already loaded silently keeps the first, so a changed
source must mean a new name.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
from pathlib import Path

from .errors import BuildError, InputError

#: What the generated C must compile cleanly under (issue 2's acceptance).
STRICT_FLAGS = ("-std=c99", "-O2", "-Wall", "-Wextra", "-Werror")


def find_compiler() -> str:
    """The C compiler: ``$CC`` if set, else ``cc``; a clear error when there is none."""
    name = os.environ.get("CC", "cc")
    path = shutil.which(name)
    if path is None:
        raise BuildError(f"no C compiler: '{name}' is not on PATH (install gcc or set CC)")
    return path


def library_sources(folder: str | Path) -> list[Path]:
    """The C files of the library (every ``hrftc_*.c``; the example program is not one)."""
    folder = Path(folder)
    sources = sorted(folder.glob("hrftc_*.c"))
    if not sources:
        raise InputError(f"{folder}: no generated C sources (hrftc_*.c) found;"
                         " run `hrftc-gen generate` first")
    return sources


def _headers_sha256(folder: Path) -> bytes:
    digest = hashlib.sha256()
    for path in sorted(folder.iterdir()):
        if path.suffix in (".h", ".inc"):
            digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.digest()


def default_build_dir() -> Path | None:
    """``$HRFTC_GEN_BUILD_CACHE`` if set: objects and libraries are kept there by hash."""
    cache = os.environ.get("HRFTC_GEN_BUILD_CACHE")
    return Path(cache) if cache else None


def compile_shared_library(folder: str | Path, build_dir: str | Path,
                           flags: tuple[str, ...] = STRICT_FLAGS) -> Path:
    """Compile ``folder``'s library sources into ``build_dir/libhrftc_<hash>.so``.

    Each object is named after the hash of its source, the headers and the flags, and the
    library after the hash of its objects, so an unchanged source is not compiled again and
    a changed one always gives a new library name.
    """
    folder, build_dir = Path(folder), Path(build_dir)
    sources = library_sources(folder)
    build_dir.mkdir(parents=True, exist_ok=True)
    compiler = find_compiler()
    common = hashlib.sha256(" ".join(flags).encode() + b"\0" + _headers_sha256(folder))
    objects = []
    for source in sources:
        digest = common.copy()
        digest.update(source.read_bytes())
        obj = build_dir / f"{source.stem}_{digest.hexdigest()[:16]}.o"
        if not obj.exists():
            _run(folder, [compiler, *flags, "-fPIC", "-c", str(source), "-o"], obj)
        objects.append(obj)
    name = hashlib.sha256(b"".join(o.name.encode() for o in objects)).hexdigest()[:16]
    target = build_dir / f"libhrftc_{name}.so"
    if not target.exists():
        _run(folder, [compiler, "-shared", *map(str, objects), "-lm", "-o"], target)
    return target


def _run(folder: Path, command: list[str], target: Path) -> None:
    """Run ``command`` + [partial file], then rename it to ``target``: no half-built file."""
    partial = target.with_name(target.name + f".{os.getpid()}.partial")
    result = subprocess.run(command + [str(partial)], capture_output=True, text=True, check=False)
    if result.returncode != 0 or result.stderr.strip():
        partial.unlink(missing_ok=True)
        first = next((line for line in result.stderr.splitlines() if line.strip()), "no message")
        raise BuildError(f"compiling {folder} failed: {first}")
    partial.replace(target)


def load_library(path: str | Path) -> ctypes.CDLL:
    return ctypes.CDLL(str(Path(path).resolve()))
