"""`make cortex-m` in a single-precision generated folder: the library cross-compiled for the
Cortex-M7 and M4F with -Werror, the deployment image within its flash and RAM budget, and the
example's closed loop under QEMU printing what the host build prints."""

import re
import shutil
import subprocess
from pathlib import Path

import pytest


FLASH_BUDGET, RAM_BUDGET = 256 * 1024, 32 * 1024

needs_cross = pytest.mark.skipif(
    shutil.which("arm-none-eabi-gcc") is None,
    reason="gcc-arm-none-eabi is not installed (apt-get install gcc-arm-none-eabi"
           " libnewlib-arm-none-eabi)")
needs_qemu = pytest.mark.skipif(
    shutil.which("qemu-system-arm") is None,
    reason="qemu-system-arm is not installed (apt-get install qemu-system-arm)")


@pytest.fixture(scope="module")
def firmware_folder(single_example, tmp_path_factory):
    """A single-precision folder whose host example is built already (cortex-m-check compares
    with its output)."""
    return Path(shutil.copytree(single_example, tmp_path_factory.mktemp("cortex-m") / "fw"))


def _make(folder, *targets):
    result = subprocess.run(["make", "-j2", "--no-print-directory", *targets], cwd=folder,
                            capture_output=True, text=True, check=False, timeout=900)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    return result.stdout


@pytest.fixture(scope="module")
def report(firmware_folder):
    """`make cortex-m`, and `make cortex-m-check` beside it where QEMU is installed (one make:
    the host's build runs while the cross builds do)."""
    if shutil.which("arm-none-eabi-gcc") is None:
        pytest.skip("gcc-arm-none-eabi is not installed")
    checks = ["cortex-m-check"] if shutil.which("qemu-system-arm") else []
    return _make(firmware_folder, "cortex-m", *checks)


def _symbols(folder, image):
    table = subprocess.run(["arm-none-eabi-nm", image], cwd=folder, capture_output=True,
                           text=True, check=True).stdout
    return {line.split()[-1] for line in table.splitlines()}


@needs_cross
@pytest.mark.parametrize("cpu", ["m7", "m4f"])
def test_the_deployment_image_fits_the_budget(report, cpu):
    line = re.search(rf"cortex-{cpu} \(ajukf, HRFTC_LAW_HRFTC\): flash (\d+) bytes .*static RAM"
                     rf" (\d+) bytes", report)
    assert line, report
    flash, static_ram = map(int, line.groups())
    stack = int(re.search(rf"cortex-{cpu} .*?\n  worst (\d+) bytes", report, re.S).group(1))
    assert 50_000 < flash <= FLASH_BUDGET
    assert static_ram + stack <= RAM_BUDGET


@needs_cross
def test_the_image_carries_one_filter_and_one_step(report, firmware_folder):
    names = _symbols(firmware_folder, "cortex-m4f/firmware_ajukf_HRFTC_LAW_HRFTC.elf")
    assert {"hrftc_init", "hrftc_step", "hrftc_controller_step"} <= names
    for other in ("hrftc_step_jukf", "hrftc_ukf_step", "hrftc_aukf_step", "hrftc_jukf_step",
                  "hrftc_ajukf_step", "hrftc_plant_step", "hrftc_controller_step_jukf"):
        assert other not in names
    # single precision all through: no software double arithmetic on the M4F
    assert not any(name.startswith("__aeabi_d") for name in names)


@needs_cross
def test_the_jukf_build_option(report, firmware_folder):
    out = _make(firmware_folder, "cortex-m", "CORTEX_M_CPUS=m4f", "CORTEX_M_FILTER=jukf",
                "CORTEX_M_LAW=HRFTC_LAW_HINF")
    assert "cortex-m4f (jukf, HRFTC_LAW_HINF)" in out and "hrftc_step_jukf" in out
    names = _symbols(firmware_folder, "cortex-m4f/firmware_jukf_HRFTC_LAW_HINF.elf")
    assert "hrftc_step_jukf" in names and "hrftc_step" not in names


@needs_cross
@needs_qemu
def test_qemu_run_detects_as_the_host_run(report, firmware_folder):
    assert report.count("prints what the host prints") == 2, report
    host = (firmware_folder / "example_host.txt").read_text()
    assert host.count("alarm on actuator") == 3 and "false alarm" not in host
    for cpu in ("m7", "m4f"):
        used, reserved = map(int, re.search(r"stack: (\d+) of (\d+)", (
            firmware_folder / f"example_cortex-{cpu}.txt").read_text()).groups())
        assert 0 < used < reserved


@needs_cross
def test_a_setting_that_is_no_choice_stops_make(firmware_folder):
    for setting in ("CORTEX_M_FILTER=ukf", "CORTEX_M_LAW=7", "CORTEX_M_CPUS=m3"):
        result = subprocess.run(["make", "--no-print-directory", "cortex-m", setting],
                                cwd=firmware_folder, capture_output=True, text=True)
        assert result.returncode != 0 and setting.split("=")[0] in result.stderr, setting
