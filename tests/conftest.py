import shutil
from pathlib import Path

import pytest

from hrftc_gen.symbolic.config import GeneratorConfig

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def committed_generated() -> Path:
    """The generated/ folder committed in the repository."""
    folder = REPO / "generated"
    assert (folder / "manifest.json").is_file(), "generated/ is missing: run `hrftc-gen generate`"
    return folder


@pytest.fixture(scope="session")
def single_generated(default_config, tmp_path_factory) -> Path:
    """The default config's C generated in single precision (``generate --precision single``)."""
    from hrftc_gen.emit.codegen import render

    folder = tmp_path_factory.mktemp("single")
    for name, data in render(default_config, "single").items():
        (folder / name).write_bytes(data)
    return folder


@pytest.fixture(scope="session")
def single_example(single_generated, tmp_path_factory) -> Path:
    """A copy of the single-precision folder with its host example built (``make
    hrftc_example`` under -Werror), once for the session: a test that needs it copies the
    folder (``shutil.copytree`` keeps the times, so make finds the example up to date)."""
    import subprocess

    folder = Path(shutil.copytree(single_generated, tmp_path_factory.mktemp("single-built")
                                  / "single"))
    subprocess.run(["make", "-s", "hrftc_example", "CFLAGS=-std=c99 -O2 -Wall -Wextra -Werror"],
                   cwd=folder, check=True, capture_output=True)
    return folder


@pytest.fixture
def generated_copy(committed_generated, tmp_path) -> Path:
    """A scratch copy of generated/ that a test may build in or edit."""
    return Path(shutil.copytree(committed_generated, tmp_path / "generated"))


@pytest.fixture(scope="session")
def default_config() -> GeneratorConfig:
    return GeneratorConfig()


@pytest.fixture(scope="session")
def arm(default_config):
    return default_config.plant()


@pytest.fixture
def require_tool():
    """``require_tool("cmake")``: the tool's path, or a visible skip saying it is missing."""
    def find(name: str) -> str:
        path = shutil.which(name)
        if path is None:
            pytest.skip(f"{name} is not installed")
        return path
    return find


@pytest.fixture(scope="session", autouse=True)
def shared_build_cache(tmp_path_factory):
    """One build cache for the session: each generated source is compiled once. Under
    pytest-xdist the workers share it (their temporary folders sit in one), and build's
    per-object lock lets the first worker to need an object compile it while the others wait."""
    import os
    if os.environ.get("PYTEST_XDIST_WORKER"):
        cache = tmp_path_factory.getbasetemp().parent / "build-cache"
        cache.mkdir(exist_ok=True)
    else:
        cache = tmp_path_factory.mktemp("build-cache")
    previous = os.environ.get("HRFTC_GEN_BUILD_CACHE")
    os.environ["HRFTC_GEN_BUILD_CACHE"] = str(cache)
    yield cache
    if previous is None:
        os.environ.pop("HRFTC_GEN_BUILD_CACHE", None)
    else:
        os.environ["HRFTC_GEN_BUILD_CACHE"] = previous


@pytest.fixture(scope="session")
def c_engine(default_config):
    """The generated C of the default config, compiled once per session."""
    from hrftc_gen.run.backends import CBackend
    return CBackend(default_config)


@pytest.fixture(scope="session")
def symbolic_engine(default_config):
    from hrftc_gen.run.backends import SymbolicBackend
    return SymbolicBackend(default_config)
