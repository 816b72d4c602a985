"""The FMUs of `hrftc-gen fmu`: fmpy validates and simulates each, and the two in an fmpy
master loop reproduce `simulate` on paper-table2."""

import subprocess
import zipfile
import xml.etree.ElementTree as ET

import numpy as np
import pytest

fmpy = pytest.importorskip("fmpy", reason="fmpy (the fmu extra) is not installed")

from fmpy.fmi1 import FMICallException  # noqa: E402
from fmpy.validation import validate_fmu  # noqa: E402

from hrftc_gen.studies.calibrate import load_threshold  # noqa: E402
from hrftc_gen.cli import main  # noqa: E402
from hrftc_gen.run.cosim import TORQUE_TOLERANCE, _Slave, compare_with_simulate  # noqa: E402
from hrftc_gen.run.scenario import load_scenario  # noqa: E402

NAMES = ("hrftc_controller.fmu", "hrftc_plant.fmu")


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    folder = tmp_path_factory.mktemp("fmu") / "out"
    assert main(["fmu", "--out", str(folder)]) == 0
    return folder


@pytest.mark.parametrize("name", NAMES)
def test_fmpy_validates_and_simulates(fmus, name):
    assert validate_fmu(str(fmus / name)) == []
    result = fmpy.simulate_fmu(str(fmus / name), stop_time=0.05, step_size=0.001,
                               output_interval=0.001)
    assert len(result) == 51 and all(np.isfinite(result[n]).all() for n in result.dtype.names)


@pytest.mark.parametrize("name", NAMES)
def test_archive_has_description_binary_and_sources(fmus, name):
    identifier = name[:-4]
    with zipfile.ZipFile(fmus / name) as archive:
        names = set(archive.namelist())
        root = ET.fromstring(archive.read("modelDescription.xml"))
    assert f"binaries/linux64/{identifier}.so" in names
    listed = {f.get("name") for f in root.iter("File")}
    assert listed and all(f"sources/{n}" in names for n in listed)
    assert {"sources/fmi2Functions.h", "sources/hrftc.h"} <= names
    units = {u.get("name") for u in root.iter("Unit")}
    for variable in root.iter("ScalarVariable"):
        assert variable.get("causality") and variable.get("variability"), variable.get("name")
        typed = variable[0]
        if typed.tag == "Real" and typed.get("unit"):
            assert typed.get("unit") in units


def test_master_loop_reproduces_simulate(fmus, default_config):
    report = compare_with_simulate(fmus, default_config, load_scenario("paper-table2"),
                                   load_threshold())
    assert report["validation"] == {n: [] for n in NAMES}
    assert report["max_torque_difference"] <= TORQUE_TOLERANCE
    assert report["alarms_identical"]
    assert report["first_alarm_fmu"] == report["first_alarm_simulate"]
    assert all(t is not None for t in report["first_alarm_fmu"])
    assert report["passed"]


def test_cli_check_reports_the_comparison(fmus, tmp_path, capsys):
    scenario = tmp_path / "short.toml"
    scenario.write_text('name = "short"\nduration = 3.5\n[[faults]]\nactuator = 2\ntime = 3.0\n'
                        'loss = 0.5\n')
    assert main(["fmu", "--out", str(tmp_path / "f"), "--check", str(scenario)]) == 0
    out = capsys.readouterr().out
    assert "largest torque difference 0" in out and "alarms identical" in out


@pytest.fixture
def controller(fmus):
    slave = _Slave(fmus / "hrftc_controller.fmu", "test")
    yield slave
    slave.close()


def _initialise(fmu, **settings):
    """Through initialisation to stepping, with ``settings`` (Real parameters) set on the way."""
    c = fmu.slave
    c.setupExperiment(startTime=0.0)
    c.enterInitializationMode()
    if settings:
        c.setReal([fmu.refs[name] for name in settings], list(settings.values()))
    c.exitInitializationMode()
    return c


def test_a_step_that_is_not_the_sample_period_is_refused(controller):
    c = _initialise(controller)
    with pytest.raises(FMICallException):
        c.doStep(currentCommunicationPoint=0.0, communicationStepSize=0.002)
    c.doStep(currentCommunicationPoint=0.0, communicationStepSize=0.001)  # still usable


def test_outputs_and_fixed_parameters_cannot_be_set(controller):
    c = controller.slave
    with pytest.raises(FMICallException):
        c.setReal([controller.refs["tau[1]"]], [1.0])
    _initialise(controller)
    with pytest.raises(FMICallException):
        c.setReal([controller.refs["P0"]], [1.0])


def test_bad_settings_fail_initialisation(controller):
    with pytest.raises(FMICallException):
        _initialise(controller, threshold=2.0)  # outside (0, 1]


def test_a_rejected_measurement_gives_the_safe_torque_and_a_warning(controller):
    c = _initialise(controller)
    c.setReal([controller.refs["y[1]"]], [np.inf])
    c.doStep(currentCommunicationPoint=0.0, communicationStepSize=0.001)  # a warning, not an error
    assert c.getInteger([controller.refs["status"]])[0] < 0
    assert np.isfinite(c.getReal([controller.refs[f"tau[{j}]"] for j in (1, 2, 3)])).all()


def test_refuses_to_replace_a_folder_it_did_not_write(tmp_path, capsys):
    (tmp_path / "mine.txt").write_text("keep")
    assert main(["fmu", "--out", str(tmp_path)]) == 2
    assert "refusing to replace" in capsys.readouterr().err
    assert [p.name for p in tmp_path.iterdir()] == ["mine.txt"]


def test_check_needs_double_precision(tmp_path, capsys):
    assert main(["fmu", "--out", str(tmp_path / "f"), "--precision", "single",
                 "--check", "paper-table2"]) == 2
    assert "--precision double" in capsys.readouterr().err
    assert not (tmp_path / "f").exists()


def test_the_sources_build_with_fmpy(fmus, tmp_path, require_tool):
    """Another platform's path: fmpy's CMake project compiles the sources the FMU lists, and
    that binary steps the arm as the shipped one does."""
    require_tool("cmake")
    from fmpy.build import build_platform_binary

    folder = tmp_path / "plant"
    with zipfile.ZipFile(fmus / "hrftc_plant.fmu") as archive:
        archive.extractall(folder)
    shipped = fmpy.simulate_fmu(str(folder), stop_time=0.02, step_size=0.001)
    (folder / "binaries" / "linux64" / "hrftc_plant.so").unlink()
    (tmp_path / "build").mkdir()
    build_platform_binary(folder, build_dir=tmp_path / "build")
    rebuilt = fmpy.simulate_fmu(str(folder), stop_time=0.02, step_size=0.001)
    for name in shipped.dtype.names:
        assert np.allclose(rebuilt[name], shipped[name], rtol=1e-12, atol=1e-15), name


def test_only_the_fmi_functions_are_exported(fmus, tmp_path, require_tool):
    nm = require_tool("nm")
    with zipfile.ZipFile(fmus / "hrftc_controller.fmu") as archive:
        archive.extract("binaries/linux64/hrftc_controller.so", tmp_path)
    table = subprocess.run([nm, "-D", "--defined-only",
                            str(tmp_path / "binaries/linux64/hrftc_controller.so")],
                           capture_output=True, text=True, check=True).stdout
    names = [line.split()[-1] for line in table.splitlines()]
    assert "fmi2DoStep" in names and all(n.startswith("fmi2") for n in names)


def test_reset_forgets_the_run(controller):
    c = _initialise(controller, **{f"x_hat0[{i}]": 0.1 for i in range(1, 7)})
    for k in range(5):
        c.doStep(currentCommunicationPoint=k * 0.001, communicationStepSize=0.001)
    c.reset()
    c = _initialise(controller)
    c.setReal([controller.refs["y[1]"]], [np.inf])  # rejected: the outputs it does not write
    c.doStep(currentCommunicationPoint=0.0, communicationStepSize=0.001)
    assert c.getReal([controller.refs[f"x_hat[{i}]"] for i in range(1, 7)]) == [0.0] * 6


@pytest.fixture
def plant(fmus):
    slave = _Slave(fmus / "hrftc_plant.fmu", "test")
    yield slave
    slave.close()


def test_initial_outputs_are_calculated_in_initialisation_mode(plant):
    p = plant.slave
    p.setupExperiment(startTime=0.0)
    p.enterInitializationMode()
    p.setReal([plant.refs["x0[1]"], plant.refs["x0[4]"]], [0.25, -1.5])
    assert p.getReal([plant.refs["theta[1]"], plant.refs["omega[1]"]]) == [0.25, -1.5]
    p.exitInitializationMode()
    assert p.getReal([plant.refs["theta[1]"]]) == [0.25]


def test_the_guid_changes_with_the_start_values(default_config):
    from hrftc_gen.emit.fmu import _guid, controller_fmu

    starts = {"x_hat0": (0.0,) * 6, "P0": 10.0, "Q0": 1e-10, "R0": 0.01, "threshold": 0.045,
              "warmup": 2.0}
    other = dict(starts, threshold=0.03)
    assert (_guid(controller_fmu(starts), default_config, "double")
            != _guid(controller_fmu(other), default_config, "double"))


def test_check_says_where_a_recovery_parts_the_runs(fmus, default_config):
    """hrftc_step recovers an unusable state; simulate's controller step has no recovery: the
    check compares up to the first recovery and does not pass."""
    report = compare_with_simulate(fmus, default_config, load_scenario("paper-varying-noise"),
                                   load_threshold())
    assert report["recoveries"] > 0 and not report["passed"]
    assert report["failures"] == ["hrftc_step recovered its state, which simulate's step cannot"]
    assert 4.0 < report["compared_until"] < 8.0  # inside the noisy phase
    assert report["max_torque_difference"] <= TORQUE_TOLERANCE and report["alarms_identical"]


def test_the_plant_refuses_a_loss_outside_its_range(plant):
    p = _initialise(plant)
    before = p.getReal([plant.refs["theta[1]"]])
    p.setReal([plant.refs["rho[1]"]], [1.5])
    with pytest.raises(FMICallException):
        p.doStep(currentCommunicationPoint=0.0, communicationStepSize=0.001)
    assert p.getReal([plant.refs["theta[1]"]]) == before
    assert p.getInteger([plant.refs["status"]])[0] < 0


def test_before_the_first_step_the_law_is_h_infinity(controller):
    c = _initialise(controller)
    assert c.getReal([controller.refs["phi1"]]) == [1.0]
    assert c.getInteger([controller.refs["active_law"]]) == [0]
