"""Scenario files: the packaged paper scenarios, and one-line errors for bad ones."""

import numpy as np
import pytest

from hrftc_gen.cli import main
from hrftc_gen.errors import InputError
from hrftc_gen.run.scenario import PACKAGED, load_scenario, scenario_from_dict


@pytest.mark.parametrize("name", PACKAGED)
def test_packaged_scenarios_load(name):
    scenario = load_scenario(name)
    assert scenario.name == name
    assert scenario.filter.Q0 == 1e-10 and scenario.filter.R0 == 0.01  # the unknown-noise start
    assert scenario.x0 == (-0.5,) * 6


def test_paper_fault_tables():
    t2 = load_scenario("paper-table2")
    assert [(f.actuator, f.time, f.loss) for f in t2.faults] == [(1, 3.0, 0.3), (2, 4.0, 0.7),
                                                                  (3, 6.0, 0.9)]
    t4 = load_scenario("paper-table4")
    assert sorted((f.actuator, f.time, f.loss) for f in t4.faults) == [(1, 3.0, 0.7), (2, 6.0, 0.5),
                                                                        (3, 3.0, 0.7)]
    varying = load_scenario("paper-varying-noise")
    q, r = varying.noise_levels(np.array([1.0, 5.0, 9.0]))
    assert list(q) == [1e-9, 1e-1, 1e-9] and list(r) == [1e-5, 1e-3, 1e-5]


def test_reference_is_smooth_and_consistent():
    ref = load_scenario("paper-table2").reference
    t = np.arange(0, 5, 1e-4)
    theta, omega, alpha = ref.evaluate(t)
    np.testing.assert_allclose(np.gradient(theta, t, axis=0)[5:-5], omega[5:-5], atol=1e-5)
    np.testing.assert_allclose(np.gradient(omega, t, axis=0)[5:-5], alpha[5:-5], atol=1e-3)
    assert np.all(np.abs(omega) <= 5.2)  # inside the verified velocity range (±5 rad/s, nearly)
    # Square-like acceleration: joint 1 pushes hard most of the time.
    assert np.mean(np.abs(alpha[:, 0]) > 0.5 * np.abs(alpha[:, 0]).max()) > 0.8


@pytest.mark.parametrize("data, fragment", [
    ({"nmae": "x"}, "unknown key 'nmae'"),
    ({"duration": "ten"}, "duration: expected a finite number >= 0.01, <= 3600"),
    ({"faults": [{"actuator": 4, "time": 1.0, "loss": 0.2}]}, "faults[0].actuator: expected an integer in 1..3"),
    ({"faults": [{"actuator": 1, "time": 1.0, "loss": 1.0}]}, "faults[0].loss: expected a number in [0, 1)"),
    ({"faults": [{"actuator": 1, "time": 1.0, "loss": -0.1}]}, "faults[0].loss: expected a finite number >= 0"),
    ({"faults": [{"actuator": 1, "time": 1.0}]}, "faults[0].loss: missing"),
    ({"faults": [{"actuator": 1, "time": 1.0, "loss": 0.1, "size": 2}]}, "unknown key 'faults[0].size'"),
    ({"faults": {"actuator": 1}}, "faults: expected an array of tables"),
    ({"plant": {"x0": [0, 0, 0]}}, "plant.x0: expected a list of 6 finite numbers"),
    ({"noise": [{"start": 1.0}]}, "noise: expected a phase with start = 0.0"),
    ({"noise": [{"start": 0.0, "process": -1}]}, "noise[0].process: expected a finite number >= 0"),
    ({"filter": {"Q0": 0}}, "filter.Q0: expected a finite number >= 1e-12"),
    ({"reference": {"harmonics": 0}}, "reference.harmonics: expected an integer in 1..20"),
    ({"detector": {"threshold": 2.0}}, "detector.threshold: expected a finite number > 0, <= 1"),
])
def test_bad_scenario_is_one_line_naming_the_key(data, fragment):
    with pytest.raises(InputError) as error:
        scenario_from_dict(data, "bad.toml")
    message = str(error.value)
    assert message.startswith("bad.toml: ") and fragment in message and "\n" not in message


def test_simulate_with_a_bad_scenario_exits_2_and_writes_nothing(tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text('name = "bad"\n[[faults]]\nactuator = 5\ntime = 1.0\nloss = 0.2\n')
    out = tmp_path / "out"
    assert main(["simulate", "--scenario", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "faults[0].actuator" in err and str(path) in err and err.count("\n") == 1
    assert not out.exists()


def test_unknown_scenario_name(capsys):
    assert main(["simulate", "--scenario", "paper-table9", "--no-plots"]) == 2
    assert "no such scenario" in capsys.readouterr().err


def test_simulate_refuses_a_foreign_output_folder_before_running(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep")
    assert main(["simulate", "--scenario", "paper-table2", "--out", str(out)]) == 2
    assert "refusing to replace" in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["notes.txt"]
