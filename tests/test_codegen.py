"""generated/: reproducible to the byte, strict-C99 clean, no heap, no mutable globals."""

import difflib
import hashlib
import json
import os
import re
import subprocess
from concurrent.futures import ThreadPoolExecutor

import casadi as ca
import pytest

from hrftc_gen import __version__
from hrftc_gen.emit.build import (STRICT_FLAGS, compile_objects, default_build_dir, find_compiler,
                             library_sources)
from hrftc_gen.emit.codegen import MANIFEST, generate, render, write_folder
from hrftc_gen.errors import InputError
from hrftc_gen.emit.registry import registry


def _text_diff(expected: bytes, actual: bytes, name: str) -> str:
    return "".join(difflib.unified_diff(expected.decode().splitlines(True),
                                        actual.decode().splitlines(True),
                                        f"committed/{name}", f"regenerated/{name}", n=2))[:4000]


def test_committed_generated_is_current(committed_generated, default_config, tmp_path):
    fresh = generate(default_config, tmp_path / "fresh")
    committed = sorted(p.name for p in committed_generated.iterdir())
    regenerated = sorted(p.name for p in fresh.iterdir())
    assert committed == regenerated, "file list differs: run `hrftc-gen generate` and commit"
    for name in regenerated:
        expected = (committed_generated / name).read_bytes()
        actual = (fresh / name).read_bytes()
        assert expected == actual, "generated/ is stale; run `hrftc-gen generate`:\n" + \
            _text_diff(expected, actual, name)


def test_generation_is_deterministic(default_config):
    assert render(default_config) == render(default_config)


def test_every_registered_function_is_emitted(committed_generated, default_config):
    header = (committed_generated / "hrftc.h").read_text()
    for entry in registry(default_config):
        assert re.search(rf"\bint hrftc_{entry.name}\(", header), entry.name


def test_manifest_records_provenance(committed_generated, default_config):
    manifest = json.loads((committed_generated / MANIFEST).read_text())
    assert manifest["generator"] == "hrftc-gen"
    assert manifest["generator_version"] == __version__
    assert manifest["casadi_version"] == ca.__version__
    assert manifest["config_sha256"] == default_config.sha256()
    assert len(manifest["templates_sha256"]) == 64
    files = {p.name for p in committed_generated.iterdir()} - {MANIFEST}
    assert set(manifest["files"]) == files
    for name, digest in manifest["files"].items():
        assert hashlib.sha256((committed_generated / name).read_bytes()).hexdigest() == digest


def test_sources_are_ascii_and_say_generated(committed_generated):
    for path in committed_generated.iterdir():
        text = path.read_text(encoding="ascii")  # raises on any non-ASCII byte
        if path.name != MANIFEST:
            assert "generated" in text.splitlines()[0].lower(), path.name


def test_no_heap_use(committed_generated):
    heap = re.compile(r"\b(malloc|calloc|realloc|free|alloca)\s*\(")
    for path in committed_generated.iterdir():
        if path.suffix in (".c", ".h", ".inc"):
            assert not heap.search(path.read_text()), path.name


def _compile_objects(folder, tmp_path):
    """The library's objects as every host build compiles them (build.compile_objects, under
    STRICT_FLAGS, so the session's build cache has them already), and the example, bench and
    fuzz programs beside them under the same flags."""
    cc = find_compiler()

    def compiled(source):
        obj = tmp_path / (source.stem + ".o")
        result = subprocess.run([cc, *STRICT_FLAGS, "-c", str(source), "-o", str(obj)],
                                capture_output=True, text=True)
        assert result.returncode == 0 and not result.stderr, f"{source.name}:\n{result.stderr}"
        return obj

    library = library_sources(folder)
    objects = compile_objects(folder, default_build_dir() or tmp_path, library)
    # The Cortex-M start-up and firmware are ARM code: test_cortex_m cross-compiles them.
    programs = sorted(p for p in folder.glob("*.c")
                      if p not in library and not p.name.startswith("cortex_m_"))
    with ThreadPoolExecutor(os.cpu_count() or 1) as pool:  # independent compiles: every core
        return objects + list(pool.map(compiled, programs))


@pytest.fixture(scope="module")
def strict_objects(committed_generated, tmp_path_factory):
    """Every .c of generated/ compiled once under the strict flags (-pedantic among them)."""
    return _compile_objects(committed_generated, tmp_path_factory.mktemp("strict"))


def test_compiles_strict_c99_without_warnings(strict_objects):
    assert len(strict_objects) >= 3


def test_no_mutable_global_state_and_all_symbols_prefixed(strict_objects, require_tool):
    nm = require_tool("nm")
    for obj in strict_objects:
        if obj.stem.endswith("_main"):  # the example and fuzz programs, not the library
            continue
        table = subprocess.run([nm, str(obj)], capture_output=True, text=True, check=True).stdout
        for line in table.splitlines():
            fields = line.split()
            kind, name = fields[-2], fields[-1]
            # Writable data (.data, .bss, common) would be state shared between calls.
            assert kind not in "BbDdCGgSsV", f"{obj.name}: mutable global {name} ({kind})"
            if kind in "TRW":
                assert name.startswith("hrftc_"), f"{obj.name}: exported {name} lacks hrftc_"


def test_write_folder_refuses_a_foreign_folder_and_keeps_it(tmp_path, default_config):
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    with pytest.raises(InputError, match="not hrftc-gen output"):
        generate(default_config, foreign)
    assert [p.name for p in foreign.iterdir()] == ["notes.txt"]


def test_write_folder_replaces_earlier_output_whole(tmp_path):
    out = tmp_path / "out"
    write_folder({"manifest.json": b'{"generator": "hrftc-gen", "files": {"stale.c": ""}}',
                  "stale.c": b""}, out)
    write_folder({"manifest.json": b'{"generator": "hrftc-gen", "files": {"new.c": ""}}',
                  "new.c": b"x"}, out)
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json", "new.c"]
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # no scratch folder left behind
