"""Compile a generated folder with the system C compiler into a shared library for the host.

The library's file name carries a hash of its sources and flags: a process that loads a
second library under a name it has already loaded silently keeps the first, so a changed
source must mean a new name.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import fcntl
import functools
import hashlib
import os
import re
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from ..errors import BuildError, InputError

#: What the generated C must compile cleanly under (issue 2's acceptance); the host library is
#: built under them too, so the strictness check reuses its objects.
STRICT_FLAGS = ("-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic")


def find_compiler() -> str:
    """The C compiler: ``$CC`` if set, else ``cc``; a clear error when there is none."""
    name = os.environ.get("CC", "cc")
    path = shutil.which(name)
    if path is None:
        raise BuildError(f"no C compiler: '{name}' is not on PATH (install gcc or set CC)")
    return path


#: The host-only source the shared library adds to the firmware's (POSIX threads).
BATCH_SOURCE = "batch_engine.c"


@functools.lru_cache(maxsize=1)
def batch_flags() -> tuple[str, ...]:
    """How the host-only batch engine is compiled: threads, this machine's vector instructions
    for its lanes, no FMA contraction (a lane does a call's arithmetic exactly) and no errno;
    glibc's vector sin and cos (libmvec) where the system has them (looked up once: finding a
    library runs ldconfig)."""
    flags = ("-pthread", "-march=native", "-ffp-contract=off", "-fno-math-errno")
    return flags + (("-DHRFTC_LIBMVEC",) if ctypes.util.find_library("mvec") else ())


def library_sources(folder: str | Path, batch: bool = True) -> list[Path]:
    """The C files of the library (every ``hrftc_*.c``; the example program is not one), and
    (``batch``) the batch engine's where the folder has it."""
    folder = Path(folder)
    sources = sorted(folder.glob("hrftc_*.c"))
    if not sources:
        raise InputError(f"{folder}: no generated C sources (hrftc_*.c) found;"
                         " run `hrftc-gen generate` first")
    return sources + ([folder / BATCH_SOURCE] if batch and (folder / BATCH_SOURCE).is_file() else [])


LOCAL_INCLUDE = re.compile(rb'^\s*#\s*include\s+"([^"]+)"', re.MULTILINE)


def _included_files(folder: Path, source: Path) -> list[Path]:
    """The folder's files ``source`` includes, directly or through them (sorted)."""
    seen: set[Path] = set()
    pending = [source]
    while pending:
        for name in LOCAL_INCLUDE.findall(pending.pop().read_bytes()):
            path = folder / name.decode()
            if path.is_file() and path not in seen:
                seen.add(path)
                pending.append(path)
    return sorted(seen)


def default_build_dir() -> Path | None:
    """``$HRFTC_GEN_BUILD_CACHE`` if set: objects and libraries are kept there by hash."""
    cache = os.environ.get("HRFTC_GEN_BUILD_CACHE")
    return Path(cache) if cache else None


def compile_objects(folder: str | Path, build_dir: str | Path, sources: list[Path],
                    flags: tuple[str, ...] = STRICT_FLAGS) -> list[Path]:
    """Compile ``sources`` (files of ``folder``) into position-independent objects in
    ``build_dir``, each named after the hash of its source, the files it includes and the
    flags, so that an unchanged source is not compiled again (editing the model's maths does
    not recompile the controller) and a changed one always gives a new name."""
    folder, build_dir = Path(folder), Path(build_dir)
    build_dir.mkdir(parents=True, exist_ok=True)
    compiler = find_compiler()
    common = hashlib.sha256(" ".join(flags).encode() + b"\0")
    objects, commands = [], []
    for source in sources:  # an object's name hashes its source and what that includes
        digest = common.copy()
        for path in [source] + _included_files(folder, source):
            digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
        obj = build_dir / f"{source.stem}_{digest.hexdigest()[:16]}.o"
        threads = list(batch_flags()) if source.name == BATCH_SOURCE else []
        if not obj.exists():
            commands.append(([compiler, *flags, *threads, "-fPIC", "-c", str(source), "-o"], obj))
        objects.append(obj)
    if commands:  # the first use of a configuration: say why nothing seems to happen
        print(f"hrftc-gen: compiling {len(commands)} C source(s) of {folder.name} into"
              f" {build_dir} (once per configuration, up to a minute or two)", file=sys.stderr)
    # The sources compile independently: one compiler per core (the controller's and the
    # batch engine's are the long ones).
    with ThreadPoolExecutor(max(1, min(len(commands), os.cpu_count() or 1))) as pool:
        for done in [pool.submit(_compile_once, folder, command, obj) for command, obj in commands]:
            done.result()
    return objects


def _compile_once(folder: Path, command: list[str], obj: Path) -> None:
    """Compile ``obj`` unless another process sharing the build folder (a campaign's workers,
    parallel test sessions) has: the first takes the object's lock and compiles, the others
    wait for it and find the object made."""
    with open(obj.with_name(obj.name + ".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not obj.exists():
            run_compiler(folder, command, obj)


def compile_shared_library(folder: str | Path, build_dir: str | Path,
                           flags: tuple[str, ...] = STRICT_FLAGS, batch: bool = True) -> Path:
    """Compile ``folder``'s library sources into ``build_dir/libhrftc_<hash>.so``
    (:func:`compile_objects`; the library is named after the hash of its objects)."""
    folder, build_dir = Path(folder), Path(build_dir)
    objects = compile_objects(folder, build_dir, library_sources(folder, batch), flags)
    name = hashlib.sha256(b"".join(o.name.encode() for o in objects)).hexdigest()[:16]
    target = build_dir / f"libhrftc_{name}.so"
    if not target.exists():
        vector_maths = ["-lmvec"] if "-DHRFTC_LIBMVEC" in batch_flags() else []
        run_compiler(folder, [find_compiler(), "-shared", *map(str, objects), "-pthread", *vector_maths,
                      "-lm", "-o"], target)
    return target


#: A line of the compiler's output that is a warning or an error, not a note.
COMPILER_COMPLAINT = re.compile(r":\s*(warning|error|fatal error):")


def run_compiler(folder: Path, command: list[str], target: Path) -> None:
    """Run ``command`` + [partial file], then rename it to ``target``: no half-built file."""
    partial = target.with_name(target.name + f".{os.getpid()}.partial")
    result = subprocess.run(command + [str(partial)], capture_output=True, text=True, check=False)
    # Any warning fails the build; a note alone does not (gcc notes that it stops tracking
    # columns in a source of some megabytes, the maths of a 6-joint arm).
    if result.returncode != 0 or COMPILER_COMPLAINT.search(result.stderr):
        partial.unlink(missing_ok=True)
        first = next((line for line in result.stderr.splitlines() if line.strip()), "no message")
        raise BuildError(f"compiling {folder} failed: {first}")
    partial.replace(target)


def load_library(path: str | Path) -> ctypes.CDLL:
    return ctypes.CDLL(str(Path(path).resolve()))
