"""Reading and checking the TOML files a user writes (generator config, later scenarios).

Every check raises :class:`InputError` with one line that names the file, the dotted key and
the expected form, so a typo never turns into a silent default.
"""

from __future__ import annotations

import importlib.resources
import math
import sys
from pathlib import Path
from typing import Any

from .errors import InputError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib


#: The largest TOML file read: the packaged ones are a few kB, so 1 MB is a mistake (or
#: /dev/zero), never a scenario.
MAX_FILE_BYTES = 1_000_000
#: How deeply arrays and tables may nest: the readers use two levels, tomllib recurses per level.
MAX_NESTING = 20


def read_text(path: str | Path, expected: str) -> str:
    """The UTF-8 text of ``path``, at most ``MAX_FILE_BYTES`` of it read whatever the file is
    (/dev/zero included); ``expected`` ("a TOML file") names what it should have been."""
    path = Path(path)
    if path.is_fifo():  # opening a named pipe waits for a writer
        raise InputError(f"{path}: is a named pipe, expected {expected}")
    try:
        with path.open("rb") as handle:
            data = handle.read(MAX_FILE_BYTES + 1)
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a folder, expected {expected}") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read it ({exc.strerror}), expected {expected}") from None
    if len(data) > MAX_FILE_BYTES:
        raise InputError(f"{path}: larger than {MAX_FILE_BYTES:,} bytes, expected {expected}"
                         " of a few kB")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not UTF-8 (byte {exc.start}), expected {expected}") from None


def load_toml(path: str | Path) -> dict[str, Any]:
    """Parse ``path``; a missing, oversized, non-UTF-8, too deeply nested or malformed file is
    an :class:`InputError`."""
    text = read_text(path, "a TOML file")
    try:
        document = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML ({exc})") from None
    except RecursionError:  # tomllib parses nested arrays by recursion
        raise InputError(f"{path}: arrays or tables nested too deeply, expected at most"
                         f" {MAX_NESTING} levels") from None
    depth = _nesting_depth(document)
    if depth > MAX_NESTING:
        raise InputError(f"{path}: arrays or tables nested {depth} deep, expected at most"
                         f" {MAX_NESTING}")
    return document


def _nesting_depth(value: Any) -> int:
    """How deeply ``value``'s lists and tables nest (a scalar is 0)."""
    if isinstance(value, dict):
        return 1 + max(map(_nesting_depth, value.values()), default=0)
    if isinstance(value, list):
        return 1 + max(map(_nesting_depth, value), default=0)
    return 0


def load_packaged_or_file(text: str, folder: str, packaged: tuple[str, ...],
                          what: str) -> tuple[dict[str, Any], str]:
    """The TOML document named ``text``: a packaged one (``hrftc_gen/<folder>/<text>.toml``)
    or a file, with the name its errors go by."""
    if text in packaged:
        resource = importlib.resources.files("hrftc_gen") / folder / f"{text}.toml"
        with importlib.resources.as_file(resource) as path:
            return load_toml(path), text
    path = Path(text)
    if not path.suffix and not path.exists():
        raise InputError(f"{text}: no such {what} (expected one of {', '.join(packaged)}"
                         " or a .toml file)")
    return load_toml(path), str(path)


def shown(text: str, limit: int = 60) -> str:
    """``text`` as an error message may show it: on one line (a control character escaped, as
    repr escapes it) and at most about ``limit`` characters (a 10 MB string is not a line)."""
    if not text.isprintable():
        text = repr(text)[1:-1]
    return text if len(text) <= limit else text[:limit] + f"... ({len(text)} characters)"


class TableReader:
    """Checked access to one TOML table; ``where`` is the file name used in messages."""

    def __init__(self, table: Any, where: str, prefix: str = ""):
        if not isinstance(table, dict):
            raise InputError(f"{where}: {prefix.rstrip('.') or 'file'} must be a table")
        self.table, self.where, self.prefix = table, where, prefix

    def key(self, name: str) -> str:
        """The dotted key, as it may be shown on one line."""
        return f"{self.prefix}{shown(name)}"

    def fail(self, name: str, expected: str) -> InputError:
        return InputError(f"{self.where}: {self.key(name)}: expected {expected},"
                          f" got {shown(repr(self.table.get(name, None)))}")

    def output_name(self, default: str) -> str:
        """``name``: what an output folder is called (results/<name>/), so it must stay one:
        1 to 100 characters, no path separator, NUL or control character, not starting with
        '.' (no '..', no hidden folder) and no space at either end."""
        name = self.table.get("name", default)
        if not (isinstance(name, str) and 0 < len(name) <= 100 and not name.startswith(".")
                and name == name.strip() and not any(c in name for c in "/\\")
                and all(c.isprintable() for c in name)):
            raise self.fail("name", "1 to 100 printable characters without '/' or '\\', not"
                            " starting with '.' (it names the output folder)")
        return name

    def reject_unknown(self, allowed: tuple[str, ...] | list[str]) -> None:
        for name in self.table:
            if name not in allowed:
                shown = ", ".join(allowed)
                raise InputError(f"{self.where}: unknown key '{self.key(name)}'"
                                 f" (expected one of: {shown})")

    def sub(self, name: str) -> TableReader:
        return TableReader(self.table.get(name, {}), self.where, self.key(name) + ".")

    def number(self, name: str, default: float, *, low: float | None = None,
               high: float | None = None, low_open: bool = False) -> float:
        """A finite real number in [low, high] (or (low, high] with ``low_open``)."""
        if name not in self.table:
            return default
        value = self.table[name]
        lo = "" if low is None else (f" > {low:g}" if low_open else f" >= {low:g}")
        hi = "" if high is None else f" <= {high:g}"
        expected = "a finite number" + (lo + ("," if lo and hi else "") + hi if lo or hi else "")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise self.fail(name, expected)
        if low is not None and (value <= low if low_open else value < low):
            raise self.fail(name, expected)
        if high is not None and value > high:
            raise self.fail(name, expected)
        return float(value)

    def integer(self, name: str, default: int, *, low: int, high: int) -> int:
        if name not in self.table:
            return default
        value = self.table[name]
        if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
            raise self.fail(name, f"an integer in {low}..{high}")
        return value

    def vector(self, name: str, default: tuple[float, ...], *, size: int | None = None,
               low: float | None = None, high: float | None = None, min_size: int = 1,
               max_size: int = 1000) -> tuple[float, ...]:
        """A list of finite numbers, each in [low, high], of ``size`` (or min..max) entries."""
        if name not in self.table:
            return tuple(default)
        value = self.table[name]
        count = f"{size}" if size is not None else f"{min_size} to {max_size}"
        bounds = ("" if low is None else f" >= {low:g}") + ("" if high is None else f" <= {high:g}")
        expected = f"a list of {count} finite numbers{bounds and ' each' + bounds}"
        ok = isinstance(value, list) and (len(value) == size if size is not None
                                          else min_size <= len(value) <= max_size)
        ok = ok and all(not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)
                        and (low is None or v >= low) and (high is None or v <= high)
                        for v in value)
        if not ok:
            raise self.fail(name, expected)
        return tuple(float(v) for v in value)

    def integers(self, name: str, default: tuple[int, ...], *, size: int, low: int,
                 high: int) -> tuple[int, ...]:
        """A list of ``size`` integers, each in low..high."""
        if name not in self.table:
            return tuple(default)
        value = self.table[name]
        ok = isinstance(value, list) and len(value) == size and all(
            isinstance(v, int) and not isinstance(v, bool) and low <= v <= high for v in value)
        if not ok:
            raise self.fail(name, f"a list of {size} integers each in {low}..{high}")
        return tuple(value)

    def choice(self, name: str, default: str, allowed: tuple[str, ...] | list[str]) -> str:
        """One of the strings in ``allowed``."""
        if name not in self.table:
            return default
        if self.table[name] not in allowed:
            raise self.fail(name, "one of " + ", ".join(repr(a) for a in allowed))
        return self.table[name]

    def boolean(self, name: str, default: bool) -> bool:
        if name not in self.table:
            return default
        value = self.table[name]
        if not isinstance(value, bool):
            raise self.fail(name, "true or false")
        return value
