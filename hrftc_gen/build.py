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


def sources_sha256(folder: str | Path, flags: tuple[str, ...]) -> str:
    """Hash of every file that goes into the build, and of the flags."""
    digest = hashlib.sha256(" ".join(flags).encode() + b"\0")
    for path in sorted(Path(folder).iterdir()):
        if path.suffix in (".c", ".h", ".inc"):
            digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


def compile_shared_library(folder: str | Path, build_dir: str | Path,
                           flags: tuple[str, ...] = STRICT_FLAGS) -> Path:
    """Compile ``folder``'s library sources into ``build_dir/libhrftc_<hash>.so``."""
    folder, build_dir = Path(folder), Path(build_dir)
    sources = library_sources(folder)
    target = build_dir / f"libhrftc_{sources_sha256(folder, flags)[:16]}.so"
    if target.exists():
        return target
    build_dir.mkdir(parents=True, exist_ok=True)
    partial = target.with_suffix(".so.partial")
    command = [find_compiler(), *flags, "-fPIC", "-shared", "-o", str(partial),
               *map(str, sources), "-lm"]
    result = subprocess.run(command, capture_output=True, text=True, check=False)
    if result.returncode != 0 or result.stderr.strip():
        partial.unlink(missing_ok=True)
        first = next((line for line in result.stderr.splitlines() if line.strip()), "no message")
        raise BuildError(f"compiling {folder} failed: {first}")
    partial.rename(target)
    return target


def load_library(path: str | Path) -> ctypes.CDLL:
    return ctypes.CDLL(str(Path(path).resolve()))
