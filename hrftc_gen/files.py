"""Writing an output folder all at once: every file or none, never a half-written folder."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

from .errors import InputError


def check_replaceable(out_dir: Path, is_ours: Callable[[Path], bool], what: str) -> None:
    """Raise unless ``out_dir`` is absent, empty, or ``is_ours`` (so it may be replaced)."""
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
    check_replaceable(out_dir, is_ours, what)
    parent = out_dir.resolve().parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=parent))
    except OSError as exc:
        raise InputError(f"{out_dir}: cannot write there ({exc.strerror})") from None
    try:
        for name, data in files.items():
            target = stage / name
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(data)
        os.chmod(stage, 0o755)
        if out_dir.exists():
            backup = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.old.", dir=parent))
            backup.rmdir()
            os.rename(out_dir, backup)
            try:
                os.rename(stage, out_dir)
            except OSError:
                os.rename(backup, out_dir)
                raise
            shutil.rmtree(backup)
        else:
            os.rename(stage, out_dir)
    except OSError as exc:
        shutil.rmtree(stage, ignore_errors=True)
        raise InputError(f"{out_dir}: cannot write there ({exc.strerror})") from None
    return out_dir
