"""Writing an output folder all at once: every file or none, never a half-written folder."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

from .errors import InputError


def check_writable(target: Path) -> None:
    """Raise unless ``target`` (a file or folder to be written) could be created: its nearest
    existing ancestor must be a folder this process may write in. Checked before a long run,
    so that a typo in ``--out`` costs nothing."""
    ancestor = target.resolve().parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise InputError(f"{target}: cannot write there ({ancestor} is a file, not a folder)")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise InputError(f"{target}: cannot write there ({ancestor} is not writable)")
    try:  # os.access says yes to root everywhere, /proc included: try it
        probe = Path(tempfile.mkdtemp(prefix=".hrftc-probe-", dir=ancestor))
    except OSError as exc:
        raise InputError(f"{target}: cannot write there ({ancestor}: {exc.strerror})") from None
    probe.rmdir()


def check_writable_file(target: Path) -> None:
    """:func:`check_writable` for a file, which must not be a folder."""
    if target.is_dir():
        raise InputError(f"{target}: is a folder, expected a file name")
    check_writable(target)


def write_file(target: Path, data: bytes) -> None:
    """Write ``target`` whole or not at all (a sibling partial file, then a rename)."""
    check_writable_file(target)
    partial = target.with_name(target.name + f".{os.getpid()}.partial")
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        partial.write_bytes(data)
        partial.replace(target)
    except OSError as exc:
        partial.unlink(missing_ok=True)
        raise InputError(f"{target}: cannot write there ({exc.strerror})") from None


def check_replaceable(out_dir: Path, is_ours: Callable[[Path], bool], what: str) -> None:
    """Raise unless ``out_dir`` is absent, empty, or ``is_ours`` (so it may be replaced)."""
    check_writable(out_dir)
    if out_dir.exists() and not (out_dir.is_dir() and (not any(out_dir.iterdir())
                                                        or is_ours(out_dir))):
        raise InputError(f"{out_dir}: refusing to replace a folder that is not {what}"
                         " (expected an empty folder or one this command wrote)")


def replace_folder(files: dict[str, bytes], out_dir: str | Path,
                   is_ours: Callable[[Path], bool], what: str) -> Path:
    """Replace ``out_dir`` by exactly ``files`` (names may contain '/').

    The files are written to a sibling scratch folder first and swapped in by rename, so an
    error leaves the previous folder as it was. An existing folder is replaced only when it is
    empty or ``is_ours(folder)`` says this tool wrote it (``what`` names such a folder in the
    error message).
    """
    out_dir = Path(out_dir)
    with staged_folder(out_dir, is_ours, what) as stage:
        for name, data in files.items():
            target = stage / name
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(data)
    return out_dir


@contextlib.contextmanager
def staged_folder(out_dir: Path, is_ours: Callable[[Path], bool], what: str):
    """A sibling scratch folder to write ``out_dir``'s new contents into (as a long run writes
    them, as it goes), put in place of ``out_dir`` when the block ends (:func:`swap_in`) and
    removed if it raises. ``out_dir`` must be replaceable (:func:`check_replaceable`) before
    and again at the swap: the writing may take a while. An OSError is an InputError."""
    check_replaceable(out_dir, is_ours, what)
    parent = out_dir.resolve().parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=parent))
    except OSError as exc:
        raise InputError(f"{out_dir}: cannot write there ({exc.strerror})") from None
    try:
        yield stage
        check_replaceable(out_dir, is_ours, what)
        swap_in(stage, out_dir)
    except OSError as exc:
        shutil.rmtree(stage, ignore_errors=True)
        raise InputError(f"{out_dir}: cannot write there ({exc.strerror})") from None
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise


def swap_in(stage: Path, out_dir: Path) -> None:
    """Put the finished folder ``stage`` (a sibling of ``out_dir``) in place of ``out_dir`` by
    renames, the previous folder put back if that fails (an OSError for the caller)."""
    os.chmod(stage, 0o755)
    if not out_dir.exists():
        os.rename(stage, out_dir)
        return
    backup = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.old.", dir=stage.parent))
    backup.rmdir()
    os.rename(out_dir, backup)
    try:
        os.rename(stage, out_dir)
    except OSError:
        os.rename(backup, out_dir)
        raise
    shutil.rmtree(backup)
