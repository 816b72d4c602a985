import shutil
from pathlib import Path

import pytest

from hrftc_gen.config import GeneratorConfig

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def committed_generated() -> Path:
    """The generated/ folder committed in the repository."""
    folder = REPO / "generated"
    assert (folder / "manifest.json").is_file(), "generated/ is missing: run `hrftc-gen generate`"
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
