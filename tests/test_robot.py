"""Another arm than the A465, from its URDF: `generate --robot` emits the same controller sized
for its joints, the folder's manifest keeps the arm so that `verify` needs nothing else, the
example detects a loss of each actuator, and a URDF the model cannot take is one line, exit 2,
nothing written. (tests/test_urdf.py holds the model itself to Pinocchio.)"""

import csv
import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("adam", reason="the URDF model needs adam-robotics (the dev extra)")

from hrftc_gen.cli import main  # noqa: E402
from hrftc_gen.emit.codegen import MANIFEST  # noqa: E402
from hrftc_gen.symbolic.config import (GeneratorConfig, config_from_dict, load_config,  # noqa: E402
                                       robot_from_file)
from hrftc_gen.errors import InputError  # noqa: E402
from hrftc_gen.emit.verify import verify_folder  # noqa: E402
from hrftc_gen.run.scenario import load_scenario  # noqa: E402
from hrftc_gen.studies.campaign import load_spec  # noqa: E402

ROBOTS = Path(__file__).resolve().parents[1] / "hrftc_gen" / "robots"
UNSEEN = Path(__file__).resolve().parent / "data" / "unseen4.urdf"


@pytest.fixture(scope="module")
def planar(tmp_path_factory) -> Path:
    """generated/ of the packaged 2-joint planar arm."""
    out = tmp_path_factory.mktemp("planar2") / "generated"
    assert main(["generate", "--robot", str(ROBOTS / "planar2.urdf"), "--out", str(out)]) == 0
    return out


def test_the_folder_is_sized_for_the_arm_and_keeps_it(planar):
    header = (planar / "hrftc.h").read_text()
    assert "#define HRFTC_N_JOINTS 2" in header and "#define HRFTC_N_STATES 4" in header
    manifest = json.loads((planar / MANIFEST).read_text())
    robot = manifest["config"]["robot"]
    assert robot["description"] == (ROBOTS / "planar2.urdf").read_text()
    assert "parameters" not in manifest["config"]  # Table 1 is the A465's
    config = config_from_dict(manifest["config"], "manifest")
    assert config.n_joints == 2 and config.sha256() == manifest["config_sha256"]
    assert config.filter.gate_patience == (1000, 1000, 0, 0)
    assert len(config.control.tau_max) == 2


def test_verify_needs_only_the_folder(planar, tmp_path):
    moved = Path(shutil.copytree(planar, tmp_path / "elsewhere"))  # no URDF beside it
    report = verify_folder(moved, samples=200)
    assert report.passed, [f.worst for f in report.functions if not f.passed]
    assert len(report.functions) == 28 and report.contract.passed


def test_the_example_finds_each_actuators_loss(planar, tmp_path, require_tool):
    make = require_tool("make")
    folder = Path(shutil.copytree(planar, tmp_path / "built"))
    result = subprocess.run([make, "-j2", "hrftc_example",
                             "CFLAGS=-std=c99 -pedantic -O2 -Wall -Wextra -Werror"],
                            cwd=folder, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    out = subprocess.run(["./hrftc_example"], cwd=folder, capture_output=True, text=True,
                         timeout=120).stdout
    alarms = re.findall(r"^\s*(\d+\.\d+) s  alarm on actuator (\d), loss estimate (\d\.\d+)"
                        r" \(fault (\d\.\d) at (\d+\.\d+) s\)$", out, re.MULTILINE)
    assert sorted(int(a[1]) for a in alarms) == [1, 2], out  # each once, no false alarm
    for time, _, _, _, onset in alarms:
        assert float(onset) <= float(time) <= float(onset) + 0.1, out
    losses = re.search(r"estimated losses \(mean of the last second\): (.*)$", out, re.MULTILINE)
    for estimate, true in re.findall(r"(\d\.\d+) \(true (\d\.\d)\)", losses.group(1)):
        assert abs(float(estimate) - float(true)) <= 0.02, out


def test_the_a465_is_the_default_and_its_config_unchanged():
    config = GeneratorConfig()
    assert config.robot is None and config.n_joints == 3
    assert "robot" not in config.as_dict() and "parameters" in config.as_dict()


def test_a_config_file_names_the_urdf_relative_to_itself(tmp_path):
    shutil.copy(UNSEEN, tmp_path / "arm.urdf")
    (tmp_path / "arm.toml").write_text('[robot]\nurdf = "arm.urdf"\njoints = ["yaw", "pitch1"]\n'
                                       '[control]\ntau_max = [30.0, 40.0]\n')
    config = load_config(tmp_path / "arm.toml")
    assert config.n_joints == 2 and config.plant().joints == ("yaw", "pitch1")
    assert config.control.tau_max == (30.0, 40.0)
    # --robot replaces the file's arm (whose per-joint settings must then fit it).
    (tmp_path / "gains.toml").write_text('[robot]\nurdf = "arm.urdf"\njoints = ["yaw"]\n'
                                         '[control]\nntsm_gain = 30.0\n')
    other = load_config(tmp_path / "gains.toml", robot_from_file(UNSEEN))
    assert other.n_joints == 4 and other.control.ntsm_gain == 30.0
    with pytest.raises(InputError, match="expected a list of 4 finite numbers"):
        load_config(tmp_path / "arm.toml", robot_from_file(UNSEEN))


@pytest.mark.parametrize("toml, message", [
    ('[robot]\nurdf = "arm.urdf"\n[parameters]\nb1 = 0.5\n', "b1..b17 are the A465's"),
    ('[robot]\nurdf = "arm.urdf"\n[control]\ntau_max = [1.0, 2.0, 3.0]\n',
     "expected a list of 4 finite numbers"),
    ('[robot]\nurdf = "arm.urdf"\n[filter]\ngate_patience = [1, 2, 3, 4, 5, 6]\n',
     "expected a list of 8 integers"),
    ('[robot]\nurdf = "arm.urdf"\ndescription = "<robot/>"\n', "expected one of urdf"),
    ('[robot]\njoints = ["yaw"]\n', "expected one of urdf"),
    ('[robot]\nurdf = "arm.urdf"\njoints = "yaw"\n', "a list of distinct joint names"),
    ('[robot]\nurdf = "absent.urdf"\n', "absent.urdf"),
])
def test_a_robot_config_that_does_not_fit_is_one_line(tmp_path, toml, message):
    shutil.copy(UNSEEN, tmp_path / "arm.urdf")
    (tmp_path / "arm.toml").write_text(toml)
    with pytest.raises(InputError) as error:
        load_config(tmp_path / "arm.toml")
    assert message in str(error.value) and "\n" not in str(error.value)


PLANAR = (ROBOTS / "planar2.urdf").read_text()

FOUR = UNSEEN.read_text()

#: URDFs the model cannot take, each with what its one-line refusal must say.
BROKEN = {
    "a loop": (FOUR.replace(
        '<joint name="tool_mount" type="fixed"><parent link="d"/>',
        '<joint name="back" type="fixed"><parent link="d"/><child link="b"/></joint>'
        '<joint name="tool_mount" type="fixed"><parent link="d"/>'), "hangs below two joints"),
    "a joint to a link it does not define": (
        FOUR.replace('<child link="tool"/>', '<child link="ghost"/>'),
        "names link 'ghost', which the URDF does not define"),
    "a joint defined twice": (FOUR.replace('name="pitch2"', 'name="pitch1"'),
                              "joint 'pitch1' is defined twice"),
    "a negative damping": (PLANAR.replace('damping="0.3"', 'damping="-0.3"'),
                           "damping -0.3, expected a finite number >= 0"),
    "an axis of length 0": (FOUR.replace('<axis xyz="0 1 0"/>', '<axis xyz="0 0 0"/>'),
                            "axis 0 0 0, expected a finite vector of nonzero length"),
    "an inertial without inertia": (
        re.sub(r'(<link name="c"><inertial>.*?)<inertia [^>]*/>', r"\1", FOUR, flags=re.DOTALL),
        "link 'c' has an <inertial> without <inertia>"),
    # a point mass on the elbow's axis: the elbow moves nothing, D(q) is singular
    "a joint that moves no mass": (re.sub(
        r'(<link name="fore">\s*<inertial>\s*)<origin [^>]*/>(\s*<mass [^>]*/>\s*)<inertia [^>]*/>',
        r'\1<origin xyz="0 0 0" rpy="0 0 0"/>\2<inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>',
        PLANAR), "the mass matrix D(q) is singular"),
    "a tree": (FOUR.replace(
        '</robot>', '<link name="e"><inertial><mass value="1"/><inertia ixx="1" ixy="0" ixz="0"'
        ' iyy="1" iyz="0" izz="1"/></inertial></link><joint name="side" type="revolute">'
        '<parent link="a"/><child link="e"/><axis xyz="1 0 0"/><limit lower="-1" upper="1"'
        ' effort="1" velocity="1"/></joint></robot>'), "not a serial chain"),
    "a floating joint": (FOUR.replace('name="slide" type="prismatic"',
                                      'name="slide" type="floating"'), "joint 'slide' is floating"),
    "a planar joint": (FOUR.replace('name="slide" type="prismatic"', 'name="slide" type="planar"'),
                       "joint 'slide' is planar"),
    "a prismatic joint with a rotated origin": (
        FOUR.replace('<origin xyz="0.3 0 0" rpy="0 0 0"/><axis xyz="0.8 0 0.6"/>',
                     '<origin xyz="0.3 0 0" rpy="0 0.4 0"/><axis xyz="0.8 0 0.6"/>'),
        "prismatic joint 'slide' has a rotated origin"),
    "a link without inertia": (re.sub(r'<link name="c">.*?</link>', '<link name="c"/>', FOUR,
                                      flags=re.DOTALL), "link 'c'"),
    "not XML": ("<robot name='x'><link", "expected a URDF"),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_generate_refuses_a_urdf_the_model_cannot_take(case, tmp_path, capsys):
    text, expected = BROKEN[case]
    urdf = tmp_path / "broken.urdf"
    assert text not in (PLANAR, FOUR)  # the case's edit took
    urdf.write_text(text)
    out = tmp_path / "out"
    assert main(["generate", "--robot", str(urdf), "--out", str(out)]) == 2
    message = capsys.readouterr().err.strip()
    assert message.count("\n") == 0 and "broken.urdf" in message, message
    assert expected in message, message
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["broken.urdf"]


def test_joints_without_a_robot_and_an_empty_name_are_refused(tmp_path, capsys):
    assert main(["generate", "--joints", "a,b", "--out", str(tmp_path / "x")]) == 2
    assert "--joints names the actuated chain of --robot" in capsys.readouterr().err
    assert main(["generate", "--robot", str(UNSEEN), "--joints", "yaw,,slide",
                 "--out", str(tmp_path / "x")]) == 2
    assert "expected joint names separated by commas" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_bench_counts_another_arms_steps(require_tool):
    from hrftc_gen.studies.bench import format_bench, robot_bench

    require_tool("valgrind")
    report = robot_bench(load_config(None, robot_from_file(ROBOTS / "planar2.urdf")), quick=True)
    counts = {e["name"]: e["instructions"] for e in report["entries"] if e["impl"] == "c -O2"}
    # The 2-joint step is smaller than the A465's (docs/model.md: about 31,000 for hrftc_step).
    assert 0 < counts["ajukf_step"] < counts["hrftc_step"] < 31_000
    assert report["footprint"]["zero_heap"] and report["robot"]["n"] == 2
    text = format_bench(report)
    assert text.splitlines()[0].startswith("arm planar2: 2 joints")
    assert "not measured: the hand-written and filterpy comparators" in text


@pytest.mark.parametrize("arm, joints", [(ROBOTS / "planar2", 2), (ROBOTS / "arm6", 6),
                                         (UNSEEN.with_suffix(""), 4)])
def test_each_example_arm_has_a_scenario_failing_each_of_its_actuators_in_turn(arm, joints):
    """The scenarios the README runs on the example arms: one loss of 0.4-0.6 per actuator, a
    second or more apart, after the warm-up (the A465 refuses an actuator it has not)."""
    path = arm.parent / f"{arm.name}-each-actuator.toml"
    scenario = load_scenario(path, joints=joints)
    assert sorted(f.actuator for f in scenario.faults) == list(range(1, joints + 1))
    assert all(0.4 <= f.loss <= 0.6 for f in scenario.faults)
    times = sorted(f.time for f in scenario.faults)
    assert times[0] >= scenario.detector.warmup + 0.5 and min(np.diff(times)) >= 1.0
    assert times[-1] <= scenario.duration - 1.0
    if joints > 3:
        with pytest.raises(InputError, match="actuator: expected an integer in 1..3"):
            load_scenario(path, joints=3)


@pytest.mark.parametrize("backend", ["c", "symbolic"])
def test_simulate_detects_a_loss_of_each_actuator(backend, tmp_path):
    out = tmp_path / "run"
    assert main(["simulate", "--robot", str(ROBOTS / "planar2.urdf"), "--scenario",
                 str(ROBOTS / "planar2-each-actuator.toml"), "--controller", "hrftc", "--backend", backend, "--out",
                 str(out)] + (["--no-plots"] if backend == "symbolic" else [])) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["actuators"]) == 2
    for actuator in summary["actuators"]:
        assert 0 <= actuator["detection_delay"] <= 0.1, actuator
        assert abs(actuator["estimated_loss"] - actuator["fault_loss"]) <= 0.02, actuator
        assert not actuator["false_alarm"], actuator
    header = (out / "trajectory.csv").read_text().splitlines()[0].split(",")
    assert header[:5] == ["time", "x1", "x2", "x3", "x4"] and header[-2:] == ["alarm1", "alarm2"]
    if backend == "c":
        assert sorted(p.name for p in (out / "figures").iterdir())[:2] == ["ftc_comparison.png",
                                                                           "losses.png"]


def test_a_scenario_sized_for_another_arm_is_one_line(tmp_path, capsys):
    assert main(["simulate", "--robot", str(ROBOTS / "planar2.urdf"), "--scenario",
                 "paper-table2", "--out", str(tmp_path / "run"), "--no-plots"]) == 2
    message = capsys.readouterr().err.strip()
    assert "plant.x0: expected a list of 4 finite numbers" in message and "\n" not in message
    assert not (tmp_path / "run").exists()


def test_calibrate_counts_another_arms_healthy_runs(tmp_path):
    out = tmp_path / "detector.json"
    assert main(["calibrate", "--robot", str(ROBOTS / "planar2.urdf"), "--hours", "0.1",
                 "--false-alarm-rate", "1000", "--out", str(out), "--campaign-out",
                 str(tmp_path / "runs"), "--no-progress"]) == 0
    result = json.loads(out.read_text())
    assert result["runs"] == 45 and 0 < result["threshold"] < 1  # 0.1 h of 8 s armed runs
    assert len(result["by_threshold"]) > 10


def test_a_grid_campaign_runs_on_a_base_written_for_the_arm(tmp_path, capsys):
    """A grid campaign varies its base scenario's faults and noise: on another arm the base must
    be written for it (the paper's, for three joints, is refused in one line), and the axes'
    actuators are the arm's."""
    robot = ["--robot", str(ROBOTS / "planar2.urdf")]
    assert main(["campaign", "--spec", "robustness-small", "--out", str(tmp_path / "c")]
                + robot) == 2
    message = capsys.readouterr().err.strip()
    assert "base: 'paper-table2' is written for 3 joints, the arm has 2" in message
    assert "\n" not in message and not (tmp_path / "c").exists()
    family = tmp_path / "family.toml"  # a family takes a base of either size
    for base in ("paper-table2", ROBOTS / "planar2-each-actuator.toml"):
        family.write_text(f'extends = "generalisation"\nbase = "{base}"\n')
        assert load_spec(family, joints=2).base.joints == 2
    spec = tmp_path / "grid.toml"
    grid = ('name = "planar2-grid"\nbase = "{}"\nduration = 5.0\nrepeats = 1\n'
            '[grid]\nactuator = {}\nloss = [0.5]\n[random]\nfault_time = [3.0, 3.5]\n')
    spec.write_text(grid.format(ROBOTS / "planar2-each-actuator.toml", "[1, 3]"))
    assert main(["campaign", "--spec", str(spec), "--out", str(tmp_path / "c")] + robot) == 2
    assert "actuator" in capsys.readouterr().err and not (tmp_path / "c").exists()
    spec.write_text(grid.format(ROBOTS / "planar2-each-actuator.toml", "[1, 2]"))
    assert main(["campaign", "--spec", str(spec), "--out", str(tmp_path / "c"), "--no-progress"]
                + robot) == 0
    rows = list(csv.DictReader((tmp_path / "c" / "runs.csv").open()))
    assert [int(r["actuator"]) for r in rows] == [1, 2]
    for row in rows:
        assert row["detected"] == "1" and float(row["detection_delay"]) <= 0.5, row
        assert abs(float(row["estimated_loss"]) - 0.5) <= 0.02 and row["false_alarm"] == "0"


def test_validate_needs_the_a465(tmp_path, capsys):
    robot = ["--robot", str(ROBOTS / "planar2.urdf")]
    assert main(["calibrate", "--validate", "5", "--out", str(tmp_path / "d.json")] + robot) == 2
    assert "--validate runs the A465's paper scenarios" in capsys.readouterr().err
    assert not (tmp_path / "d.json").exists()


def test_soak_runs_another_arm(capsys):
    assert main(["soak", "--robot", str(ROBOTS / "planar2.urdf"), "--duration", "6",
                 "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["nonfinite_samples"] == 0 and report["P"]["positive_definite"]
    assert len(report["guards"]["gated"]) == 4


def test_the_fmus_refuse_another_arm(tmp_path, capsys):
    shutil.copy(ROBOTS / "planar2.urdf", tmp_path / "arm.urdf")
    (tmp_path / "arm.toml").write_text('[robot]\nurdf = "arm.urdf"\n')
    assert main(["fmu", "--out", str(tmp_path / "fmus"), "--config",
                 str(tmp_path / "arm.toml")]) == 2
    message = capsys.readouterr().err.strip()
    assert "runs the A465 only so far" in message and "\n" not in message
    assert not (tmp_path / "fmus").exists()


def test_joint_friction_and_urdf_defaults_are_generated(tmp_path):
    """Coulomb friction (a tanh in the lanes' C) and a joint without <axis> or <origin> (URDF's
    defaults: x, the identity), and an axis not of unit length (made one)."""
    urdf = tmp_path / "arm.urdf"
    urdf.write_text(PLANAR.replace('friction="0.0"', 'friction="0.5"'))
    out = tmp_path / "out"
    assert main(["generate", "--robot", str(urdf), "--out", str(out)]) == 0
    assert "HRFTC_LANE_FUNCTION(tanh, tanh)" in (out / "batch_engine.c").read_text()
    assert "HRFTC_LANE_FUNCTION(tanh" not in (ROBOTS.parents[1] / "generated" /
                                               "batch_engine.c").read_text()
    from hrftc_gen.symbolic.urdf import UrdfArm
    unit, longer = (UrdfArm("arm.urdf", text=PLANAR.replace('<axis xyz="0 1 0"/>', axis))
                    for axis in ('<axis xyz="0 1 0"/>', '<axis xyz="0 5 0"/>'))
    q = [0.3, -0.4]
    assert np.allclose(np.asarray(unit.mass_matrix(q)), np.asarray(longer.mass_matrix(q)),
                       rtol=1e-14, atol=0)


def test_verify_refuses_a_manifest_whose_config_was_edited(planar, tmp_path, capsys):
    folder = Path(shutil.copytree(planar, tmp_path / "edited"))
    manifest = json.loads((folder / MANIFEST).read_text())
    manifest["config"]["robot"]["joints"] = ["shoulder"]
    manifest["config"]["filter"]["gate_patience"] = [1000, 0]
    manifest["config"]["control"]["tau_max"] = [1e4]
    (folder / MANIFEST).write_text(json.dumps(manifest))
    assert main(["verify", "--folder", str(folder)]) == 2
    assert "does not hash to its config_sha256" in capsys.readouterr().err
    # With the hash made to match, the C's sizes give it away.
    manifest["config_sha256"] = config_from_dict(manifest["config"], "edited").sha256()
    (folder / MANIFEST).write_text(json.dumps(manifest))
    assert main(["verify", "--folder", str(folder)]) == 2
    assert "is not the one the C was generated from" in capsys.readouterr().err


def test_an_empty_robot_table_is_refused(tmp_path):
    (tmp_path / "arm.toml").write_text("[robot]\n")
    with pytest.raises(InputError, match="robot: expected one of urdf"):
        load_config(tmp_path / "arm.toml")


def test_unknown_joint_and_missing_file(tmp_path):
    from hrftc_gen.symbolic.urdf import UrdfArm

    with pytest.raises(InputError, match="no joint named 'wrist'"):
        UrdfArm(UNSEEN, joints=("yaw", "wrist"))
    with pytest.raises(InputError, match="does not hang below"):
        UrdfArm(UNSEEN, joints=("pitch2", "pitch1"))
    with pytest.raises(InputError, match="no such file"):
        UrdfArm(tmp_path / "absent.urdf")
