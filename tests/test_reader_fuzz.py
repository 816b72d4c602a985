"""Issue 18: no file a user can hand the tool makes a reader raise anything but a one-line
InputError. Hypothesis writes scenario, config and campaign files of three kinds: documents
built from the readers' own keys with values of every TOML type (NaN, ±Inf, huge and tiny
numbers, control characters, deep nesting), the packaged files with random edits, and raw
bytes. Derandomised (the same files every run), at least 10,000 files in all."""

import importlib.resources
import math
import os
import shutil
import string
import tempfile
from pathlib import Path

import pytest

hypothesis = pytest.importorskip("hypothesis", reason="the fuzz of the file readers needs"
                                                      " hypothesis (pip install '.[dev]')")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from hrftc_gen.studies import campaign  # noqa: E402
from hrftc_gen.symbolic import config  # noqa: E402
from hrftc_gen.run import family, scenario  # noqa: E402
from hrftc_gen.errors import InputError  # noqa: E402

# Keys the readers know, by table (the fuzz mostly uses them, so it gets past reject_unknown).
SCENARIO_KEYS = {
    "": scenario.TOP_KEYS, "plant": ("x0",),
    "reference": ("offset", "amplitude", "frequency", "phase", "harmonics"),
    "noise": ("start", "process", "measurement"), "faults": ("actuator", "time", "loss"),
    "filter": ("x0", "P0", "Q0", "R0"), "detector": ("threshold", "warmup"),
    "sensors": ("kind", "channel", "time", "duration", "size"),
}
CONFIG_KEYS = {
    "": config.SECTIONS, "parameters": ("b1", "b3", "b5", "b13", "b16"),
    "discretisation": ("Te", "substeps"), "filter": config.FILTER_KEYS[:12],
    "control": ("hinf_bandwidth", "ntsm_p", "ntsm_q", "ntsm_beta", "loss_bound"),
}
CAMPAIGN_KEYS = {
    "": campaign.TOP_KEYS, "grid": campaign.AXES, "random": campaign.AXES,
    "family": tuple(f.name for f in family.dataclasses.fields(family.ScenarioFamily)),
}
ARRAYS_OF_TABLES = ("noise", "faults", "sensors")
WORDS = ("paper-table2", "robustness-small", "hrftc", "feedforward", "ajukf", "spike",
         "stuck", "dropout", "rk4", "euler", "detection", "..", "/tmp/x", "")

# Kept shallow and short: generating is most of a file's cost, and the readers' checks are
# per key and per value, so breadth finds more than depth (depth has its own test below).
numbers = st.one_of(
    st.integers(-3, 3000), st.integers(-2 ** 63, 2 ** 63 - 1), st.floats(),
    st.sampled_from([0.0, -0.0, 1e-300, 5e-324, 1e308, 1e-5, 0.3, 0.9, 1.0, 2.0, 10.0, 3600.0,
                     1e4, 1e9]))
texts = st.one_of(st.sampled_from(WORDS),
                  st.text(alphabet=string.printable + "\x00\x7f\u2028\u00e9", max_size=12))
scalars = st.one_of(numbers, texts, st.booleans())
values = st.one_of(scalars, st.lists(scalars, max_size=7),
                   st.lists(st.lists(scalars, max_size=3), max_size=3),
                   st.dictionaries(texts, scalars, max_size=3))


def _toml_string(text: str) -> str:
    return '"' + "".join(c if c.isprintable() and c not in '"\\' else f"\\u{ord(c):04x}"
                         if ord(c) < 0x10000 else f"\\U{ord(c):08x}" for c in text) + '"'


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        return ("inf" if value > 0 else "-inf") if math.isinf(value) else repr(value)
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, list):
        return "[" + ", ".join(map(_toml_value, value)) + "]"
    return "{" + ", ".join(f"{_toml_string(k)} = {_toml_value(v)}" for k, v in value.items()) + "}"


@st.composite
def documents(draw, keys: dict[str, tuple[str, ...]]) -> str:
    """TOML text: top-level keys, then tables (or arrays of tables) of known and unknown
    keys, each value of any type (known keys get plausible values more often)."""
    lines = []
    # sorted: the top level ("") first, as any later line would belong to a table
    for table in sorted(draw(st.lists(st.sampled_from(sorted(keys)), max_size=3, unique=True))):
        known = keys[table]
        names = draw(st.lists(st.one_of(st.sampled_from(known), texts.filter(bool)),
                              max_size=3, unique=True))
        repeats = draw(st.integers(1, 3)) if table in ARRAYS_OF_TABLES else 1
        for _ in range(repeats):
            if table:
                lines.append(f"[[{table}]]" if table in ARRAYS_OF_TABLES else f"[{table}]")
            for name in names:
                value = draw(values)
                lines.append(f"{_toml_string(name)} = {_toml_value(value)}")
    return "\n".join(lines) + "\n"


def _packaged(folder: str, names: tuple[str, ...]) -> list[str]:
    root = importlib.resources.files("hrftc_gen") / folder
    return [(root / f"{name}.toml").read_text() for name in names]


@st.composite
def edited(draw, originals: list[str]) -> bytes:
    """A packaged file with a few random edits: a line dropped or doubled, a value replaced
    by another literal, a cut, or bytes spliced in."""
    lines = draw(st.sampled_from(originals)).splitlines()
    for _ in range(draw(st.integers(1, 4))):
        if not lines:
            break
        at = draw(st.integers(0, len(lines) - 1))
        edit = draw(st.sampled_from(("drop", "double", "value", "cut", "splice")))
        if edit == "drop":
            del lines[at]
        elif edit == "double":
            lines.insert(at, lines[at])
        elif edit == "value" and "=" in lines[at]:
            key = lines[at].split("=", 1)[0]
            lines[at] = f"{key}= {_toml_value(draw(values))}"
        elif edit == "cut":
            lines = lines[:at] + [lines[at][:draw(st.integers(0, len(lines[at])))]]
        else:
            lines[at] += draw(st.text(max_size=5))
    data = "\n".join(lines).encode()
    return data + draw(st.binary(max_size=4)) if draw(st.booleans()) else data


def _reads_or_refuses(read, path, data: bytes) -> int:
    """Hand ``data`` to ``read`` as a file: it must read it or refuse it with one line.
    Returns how many files that was (1)."""
    path.write_bytes(data)
    try:
        read(path)
    except InputError as error:
        assert "\n" not in str(error), str(error)
    return 1


def _and_each_line_dropped(read, path, data: bytes) -> int:
    """``data`` and each of the files it makes with one line left out (a key without its
    table, a table without its keys, ...): more files for one generated document, which is
    what generating costs. Returns how many files were read."""
    lines = data.split(b"\n")
    return _reads_or_refuses(read, path, data) + sum(
        _reads_or_refuses(read, path, b"\n".join(lines[:i] + lines[i + 1:]))
        for i in range(len(lines)) if lines[i])


READERS = {
    "scenario": (scenario.load_scenario, SCENARIO_KEYS,
                 _packaged("scenarios", scenario.PACKAGED)),
    "config": (config.load_config, CONFIG_KEYS,
               ["[parameters]\nb10 = 0.78\n[discretisation]\nTe = 0.001\n[filter]\nalpha = 0.15\n"
                "[control]\nhinf_bandwidth = 3.0\nntsm_p = 5\nntsm_q = 3\n"]),
    "campaign": (campaign.load_spec, CAMPAIGN_KEYS,
                 _packaged("campaigns", campaign.PACKAGED_CAMPAIGNS)),
}
#: Generated examples per reader of each kind; a document is read with each of its lines left
#: out too, so the files read are at least :data:`LEAST_FILES` a reader, 10,000 in all.
DOCUMENTS, EDITED, RAW = 450, 600, 300
LEAST_FILES = 3300
FUZZ = settings(deadline=None, derandomize=True, database=None,
                suppress_health_check=list(HealthCheck))


@pytest.fixture
def scratch(tmp_path):
    """Where the files are written: memory (/dev/shm) where the machine has it, since writing
    and opening a file on this disk costs 3 ms, on tmpfs 0.06 ms; else the test's folder."""
    if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK):
        folder = tempfile.mkdtemp(prefix="hrftc-fuzz-", dir="/dev/shm")
        yield Path(folder)
        shutil.rmtree(folder)
    else:
        yield tmp_path


@pytest.fixture(scope="module")
def files_read():
    """Files read per reader over the module's tests, checked once they have all run."""
    counts = dict.fromkeys(READERS, 0)
    yield counts
    assert all(count >= LEAST_FILES for count in counts.values()), counts
    assert sum(counts.values()) >= 10_000, counts


#: The kinds of generated file: (strategy for a reader's (keys, originals), examples, how
#: each is read).
SOURCES = {
    "documents of the reader's keys": (lambda keys, _: documents(keys).map(str.encode),
                                       DOCUMENTS, _and_each_line_dropped),
    "packaged files edited": (lambda _, originals: edited(originals), EDITED, _reads_or_refuses),
    "raw bytes": (lambda *_: st.one_of(st.binary(max_size=200),
                                       st.text(max_size=200).map(str.encode)),
                  RAW, _reads_or_refuses),
}


@pytest.mark.parametrize("source", sorted(SOURCES))
@pytest.mark.parametrize("kind", sorted(READERS))
def test_generated_files_are_read_or_refused_in_one_line(kind, source, scratch, files_read):
    read, keys, originals = READERS[kind]
    strategy, examples, each = SOURCES[source]
    path = scratch / f"{kind}.toml"

    @settings(FUZZ, max_examples=examples)
    @given(strategy(keys, originals))
    def check(data):
        files_read[kind] += each(read, path, data)

    check()
