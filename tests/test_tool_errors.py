"""Issue 5, point 5: every bad input the tool is given is one line, a non-zero exit, and
nothing (half-)written. Bad scenario and config keys, values and types, unwritable outputs,
a missing C compiler; a hand-edited generated/ is in test_verify.py."""

import dataclasses
from pathlib import Path

import pytest

from hrftc_gen.cli import main
from hrftc_gen.symbolic.config import FILTER_KEYS, config_from_dict
from hrftc_gen.symbolic.control import ControlOptions
from hrftc_gen.errors import InputError
from hrftc_gen.symbolic.model import A465Parameters
from hrftc_gen.run.scenario import scenario_from_dict

# Every key of a scenario file, with a value of the wrong type for it (a table's keys are
# reached through a one-entry array for [[noise]], [[faults]], [[sensors]]).
SCENARIO_KEYS = {
    "name": 5, "description": 1.0, "duration": "ten", "seed": 1.5,
    "plant.x0": "zero",
    "reference.offset": 0.0, "reference.amplitude": [0.8, 0.8], "reference.frequency": "fast",
    "reference.phase": [True, 0.0, 0.0], "reference.harmonics": 2.5,
    "noise.start": "now", "noise.process": [1e-5], "noise.measurement": "low",
    "faults.actuator": "two", "faults.time": [3.0], "faults.loss": "half",
    "filter.x0": 0.0, "filter.P0": "ten", "filter.Q0": [1.0], "filter.R0": True,
    "detector.threshold": "low", "detector.warmup": [2.0],
    "sensors.kind": 1, "sensors.channel": "theta1", "sensors.time": "then",
    "sensors.duration": [0.1], "sensors.size": "big",
}
ARRAYS = {"noise": {"start": 0.0}, "faults": {"actuator": 1, "time": 1.0, "loss": 0.2},
          "sensors": {"kind": "spike", "channel": 1, "time": 1.0, "duration": 0.1, "size": 1.0}}


def _scenario_with(key: str, value) -> tuple[dict, str]:
    table, _, leaf = key.rpartition(".")
    if not table:
        return {key: value}, key
    if table in ARRAYS:
        return {table: [{**ARRAYS[table], leaf: value}]}, f"{table}[0].{leaf}"
    return {table: {leaf: value}}, key


@pytest.mark.parametrize("key", sorted(SCENARIO_KEYS))
def test_every_scenario_key_refuses_a_wrong_type(key):
    data, shown = _scenario_with(key, SCENARIO_KEYS[key])
    with pytest.raises(InputError) as error:
        scenario_from_dict(data, "s.toml")
    message = str(error.value)
    assert message.startswith(f"s.toml: {shown}: ") and "expected" in message
    assert "\n" not in message


@pytest.mark.parametrize("key", sorted(k for k, v in SCENARIO_KEYS.items()
                                       if k not in ("name", "description", "sensors.kind")))
def test_every_numeric_scenario_key_refuses_nan_and_inf(key):
    for bad in (float("nan"), float("inf")):
        value = [bad] * 6 if key.endswith(("x0",)) else (
            [bad] * 3 if key.startswith("reference.") and key != "reference.harmonics" else bad)
        data, shown = _scenario_with(key, value)
        with pytest.raises(InputError, match=rf"^s\.toml: {shown.replace('[', '.').replace(']', '.')}"):
            scenario_from_dict(data, "s.toml")


@pytest.mark.parametrize("table", ["plant", "reference", "filter", "detector", "noise", "faults",
                                   "sensors", ""])
def test_every_scenario_table_refuses_an_unknown_key(table):
    if not table:
        data, shown = {"typo": 1}, "typo"
    elif table in ARRAYS:
        data, shown = {table: [{**ARRAYS[table], "typo": 1}]}, f"{table}[0].typo"
    else:
        data, shown = {table: {"typo": 1}}, f"{table}.typo"
    with pytest.raises(InputError, match=rf"unknown key '{shown.replace('[', '.').replace(']', '.')}'"):
        scenario_from_dict(data, "s.toml")


CONFIG_KEYS = ([f"parameters.{name}" for name in A465Parameters.names()]
               + ["discretisation.Te", "discretisation.substeps"]
               + [f"filter.{name}" for name in FILTER_KEYS]
               + [f"control.{f.name}" for f in dataclasses.fields(ControlOptions)])


@pytest.mark.parametrize("key", CONFIG_KEYS)
def test_every_config_key_refuses_a_wrong_type_and_nan(key):
    section, name = key.split(".")
    for bad in ("text", float("nan")):
        value = [bad] if name == "jump_memories" else bad
        with pytest.raises(InputError) as error:
            config_from_dict({section: {name: value}}, "c.toml")
        assert str(error.value).startswith("c.toml: ") and name in str(error.value)
        assert "\n" not in str(error.value)


@pytest.mark.parametrize("key, value", [
    ("filter.alpha", 0.0), ("filter.forgetting", 1.0), ("filter.jump_memories", [1.5]),
    ("filter.gate_bound", 0.5), ("filter.gate_patience", [1, 2]), ("filter.pivot_floor", 0.1),
    ("discretisation.Te", 1.0), ("discretisation.substeps", 0), ("control.loss_bound", 1.0),
    ("control.ntsm_p", 4), ("control.hinf_peak", 1.0), ("control.smc_gain", -1.0),
])
def test_config_values_out_of_range(key, value):
    section, name = key.split(".")
    with pytest.raises(InputError, match=rf"^c\.toml: .*{name}"):
        config_from_dict({section: {name: value}}, "c.toml")


@pytest.fixture
def blocked(tmp_path):
    """A path under a regular file: nothing can be written there (even as root)."""
    (tmp_path / "a_file").write_text("")
    return tmp_path / "a_file" / "out"


@pytest.mark.parametrize("argv", [
    ["generate", "--out", "{out}"],
    ["simulate", "--scenario", "paper-table2", "--no-plots", "--out", "{out}"],
    ["calibrate", "--hours", "0.001", "--out", "{out}/detector.json"],
    ["soak", "--duration", "1", "--out", "{out}/soak.json"],
    ["bench", "--quick", "--out", "{out}/bench.json"],
])
def test_unwritable_output_is_refused_before_any_work(tmp_path, blocked, capsys, argv):
    argv = [a.replace("{out}", str(blocked)) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cannot write there" in err and "is a file, not a folder" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]


def test_an_output_file_that_is_a_folder_is_refused(tmp_path, capsys):
    assert main(["soak", "--duration", "1", "--out", str(tmp_path)]) == 2
    assert "is a folder, expected a file name" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [
    ["verify", "--out", "{generated}", "--samples", "5"],
    ["simulate", "--scenario", "paper-table2", "--no-plots", "--out", "{tmp}/run"],
])
def test_a_missing_c_compiler_is_one_line_and_exit_3(tmp_path, committed_generated, monkeypatch,
                                                      capsys, argv):
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    monkeypatch.setenv("HRFTC_GEN_BUILD_CACHE", str(tmp_path / "cache"))
    argv = [a.replace("{generated}", str(committed_generated)).replace("{tmp}", str(tmp_path))
            for a in argv]
    assert main(argv) == 3
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no C compiler" in err and "no-such-cc" in err
    assert not (tmp_path / "run").exists()


BAD_NAMES = ["../../../../tmp/x", "..", ".", ".hidden", "a/b", "a\\b", "x" * 101, "a\x00b",
             "two\nlines", " padded", "", 7]


@pytest.mark.parametrize("name", BAD_NAMES, ids=repr)
def test_a_name_that_would_leave_its_output_folder_is_refused(name):
    """Issue 18: a scenario or campaign name is an output folder's name (results/<name>/): a
    path, '..', a 10 MB string or a NUL in it is one line, naming what was expected."""
    from hrftc_gen.studies.campaign import spec_from_dict

    for read in (scenario_from_dict, spec_from_dict):
        with pytest.raises(InputError) as error:
            read({"name": name}, "s.toml")
        message = str(error.value)
        assert message.startswith("s.toml: name: expected") and "\n" not in message
        assert len(message) < 300


def test_simulate_with_a_traversing_name_writes_nothing(tmp_path, capsys, monkeypatch):
    scenario = tmp_path / "s.toml"
    scenario.write_text('name = "../../../../tmp/hrftc-escaped"\nduration = 0.1\n')
    monkeypatch.chdir(tmp_path)
    assert main(["simulate", "--scenario", str(scenario), "--no-plots"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "name: expected" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.toml"]


def test_a_folder_that_merely_mentions_a_scenario_is_not_replaced(tmp_path, capsys):
    """Issue 18: simulate replaced a folder whose summary.json held the text "my scenario
    notes" (the ownership check was a substring test); and a run folder with a user's file
    beside the run's own is not the tool's to delete either."""
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "summary.json").write_text('"my scenario notes"')
    (victim / "thesis.tex").write_text("years of work")
    argv = ["simulate", "--scenario", "paper-table2", "--no-plots", "--out", str(victim)]
    assert main(argv) == 2
    assert "refusing to replace" in capsys.readouterr().err
    assert (victim / "thesis.tex").read_text() == "years of work"
    run = tmp_path / "run"
    short = tmp_path / "short.toml"
    short.write_text('name = "short"\nduration = 3.0\n')
    argv = ["simulate", "--scenario", str(short), "--no-plots", "--out", str(run)]
    assert main(argv) == 0 and main(argv) == 0  # its own folder: replaced
    (run / "notes.txt").write_text("mine")
    assert main(argv) == 2 and (run / "notes.txt").read_text() == "mine"


def test_generate_does_not_replace_a_folder_holding_a_users_file(committed_generated, tmp_path,
                                                                capsys):
    import shutil

    folder = Path(shutil.copytree(committed_generated, tmp_path / "gen"))
    (folder / "hrftc_step.o").write_bytes(b"built")  # what make leaves is the tool's
    from hrftc_gen.emit.codegen import _is_generated_folder
    assert _is_generated_folder(folder)
    (folder / "my_driver.c").write_text("int main(void) { return 0; }\n")
    assert main(["generate", "--out", str(folder)]) == 2
    assert "refusing to replace" in capsys.readouterr().err
    assert (folder / "my_driver.c").exists()


@pytest.mark.parametrize("controller", ["feedforward", "hrftc"])
def test_a_run_shorter_than_the_warm_up_writes_valid_json(tmp_path, controller):
    """Issue 18: a 0.05 s run raised a ValueError in its summary (a 0.1 s moving window over 51
    samples), and its after-2 s figures were NaN, which is not JSON: now null."""
    import json

    scenario = tmp_path / "short.toml"
    scenario.write_text('name = "short"\nduration = 0.05\n')
    out = tmp_path / "run"
    assert main(["simulate", "--scenario", str(scenario), "--controller", controller,
                 "--no-plots", "--out", str(out)]) == 0

    def refuse(constant):
        raise AssertionError(f"{constant} in summary.json")

    summary = json.loads((out / "summary.json").read_text(), parse_constant=refuse)
    assert summary["estimation"]["position_rms_after_2s"] is None


# Issue 18's cases that were tracebacks, unbounded or accepted: each is one line and exit 2
# before any work, nothing written. (files to write in the working folder, argv, what the
# message says). A 10 MB name and 100,000-deep arrays are refused for the file's size and
# depth before anything reads a key.
D_SINGULAR = ("[parameters]\nb1 = 0.0005\nb5 = 0.0005\nb2 = 0\nb6 = 0\nb7 = 0\nb4 = 1\n"
              "b3 = 0.04362\n")  # passed a 73x73 grid; det D = -1.4e-5 at (0, 90°, -2.5°)
REFUSED = {
    "scenario not UTF-8": ({"s.toml": b'name = "x"\nduration = 1.0 # \xff\xfe\n'},
                           ["simulate", "--scenario", "s.toml"], "not UTF-8 (byte 28)"),
    "nested 100,000 deep": ({"s.toml": b"a = " + b"[" * 100_000 + b"]" * 100_000 + b"\n"},
                            ["simulate", "--scenario", "s.toml"], "nested too deeply"),
    "nested 30 deep": ({"s.toml": b"plant.x0 = " + b"[" * 30 + b"]" * 30 + b"\n"},
                       ["simulate", "--scenario", "s.toml"], "nested 32 deep, expected at most 20"),
    "a 10 MB name": ({"s.toml": b'name = "' + b"x" * 10_000_000 + b'"\n'},
                     ["simulate", "--scenario", "s.toml"], "larger than 1,000,000 bytes"),
    "a NUL in the name": ({"s.toml": b'name = "a\\u0000b"\n'}, ["simulate", "--scenario", "s.toml"],
                          "name: expected 1 to 100 printable characters"),
    "duration 1e-300": ({"s.toml": b'name = "x"\nduration = 1e-300\n'},
                        ["simulate", "--scenario", "s.toml"],
                        "duration: expected a finite number >= 0.01, <= 3600"),
    "scenario /dev/zero": ({}, ["simulate", "--scenario", "/dev/zero"], "larger than 1,000,000"),
    "config /dev/zero": ({}, ["generate", "--config", "/dev/zero", "--out", "g"],
                         "larger than 1,000,000"),
    "detector /dev/zero": ({}, ["simulate", "--scenario", "paper-table2", "--detector",
                                "/dev/zero"], "larger than 1,000,000"),
    "detector a folder": ({"d/x": b""}, ["simulate", "--scenario", "paper-table2", "--detector",
                                         "d"], "d: is a folder, expected a JSON file"),
    "detector not JSON": ({"d.json": b"[[[["}, ["soak", "--detector", "d.json"],
                          "expected a JSON file written by `hrftc-gen calibrate`"),
    "config Te 1e-300": ({"c.toml": b"[discretisation]\nTe = 1e-300\n"},
                         ["generate", "--config", "c.toml", "--out", "g"],
                         "discretisation.Te: expected a finite number >= 0.0001, <= 0.01"),
    "config Te 1e-7": ({"c.toml": b"[discretisation]\nTe = 1e-7\n"},
                       ["simulate", "--scenario", "paper-table2", "--config", "c.toml"],
                       "discretisation.Te: expected a finite number >= 0.0001"),
    "D singular between grid points": ({"c.toml": D_SINGULAR.encode()},
                                       ["generate", "--config", "c.toml", "--out", "g"],
                                       "invertible for every θ, got D11 = -0.000903 at some θ"),
    "b1 = b5 = 1e308": ({"c.toml": b"[parameters]\nb1 = 1e308\nb5 = 1e308\n"},
                        ["generate", "--config", "c.toml", "--out", "g"],
                        "parameters.b1: expected a finite number >= -1000, <= 1000"),
    "filter beta 1e308": ({"c.toml": b"[filter]\nbeta = 1e308\n"},
                          ["generate", "--config", "c.toml", "--out", "g"],
                          "filter.beta: expected a finite number >= 0, <= 100"),
    "ntsm_beta 1e308": ({"c.toml": b"[control]\nntsm_beta = 1e308\n"},
                        ["generate", "--config", "c.toml", "--out", "g"],
                        "control.ntsm_beta: expected a finite number >= 1e-06, <= 1e+06"),
    "campaign of 1e8 runs": ({"c.toml": b'name = "big"\nrepeats = 100000\n[grid]\n'
                              b'loss = [' + b"0.1, " * 999 + b'0.1]\n'},
                             ["campaign", "--spec", "c.toml"], "expected at most 1000000 runs"),
    "calibrate for 1e-30 an hour": ({}, ["calibrate", "--false-alarm-rate", "1e-30"],
                                    "expected at most 1,000,000 runs"),
    "simulate --seed -1": ({}, ["simulate", "--scenario", "paper-table2", "--seed", "-1"],
                           "--seed: expected an integer in 0..4294967295, got '-1'"),
    "verify --seed -1": ({}, ["verify", "--seed", "-1"], "--seed: expected an integer in 0.."),
    "verify --samples 1e9": ({}, ["verify", "--samples", "1000000000"],
                             "--samples: expected an integer in 1..100000"),
    "soak --duration 0.5": ({}, ["soak", "--duration", "0.5"],
                            "--duration: expected a number of seconds in [1, 86400]"),
    "soak --duration 1e-9": ({}, ["soak", "--duration", "1e-9"], "--duration: expected a number"),
    "calibrate rate nan": ({}, ["calibrate", "--false-alarm-rate", "nan"],
                           "--false-alarm-rate: expected a rate per hour in (0, 1e6]"),
    "calibrate rate -1": ({}, ["calibrate", "--false-alarm-rate", "-1"],
                          "--false-alarm-rate: expected a rate per hour"),
    "simulate --out /proc/x": ({}, ["simulate", "--scenario", "paper-table2", "--out",
                                    "/proc/hrftc-x"], "/proc/hrftc-x: cannot write there"),
}


@pytest.mark.parametrize("case", sorted(REFUSED))
def test_issue_18_inputs_are_one_line_and_exit_2_before_any_work(case, tmp_path, monkeypatch,
                                                                 capsys):
    files, argv, fragment = REFUSED[case]
    for name, data in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_bytes(data)
    monkeypatch.chdir(tmp_path)
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    try:
        code = main(argv)
    except SystemExit as stop:  # argparse's refusal of an option
        code = stop.code
    err = capsys.readouterr().err
    assert code == 2, err
    assert fragment in err, err
    lines = [line for line in err.splitlines() if not line.startswith("usage:")]
    assert len(lines) == 1 and len(lines[0]) < 400, err
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before


@pytest.mark.parametrize("seconds", ["1", "1.5"])
def test_a_soak_shorter_than_the_warm_up_reports_what_it_has(seconds, capsys):
    """`soak --duration 1` raised a TypeError formatting its report: a second has no sample
    after the 2 s warm-up, so its tracking and settled-loss figures are null, shown as '-'."""
    assert main(["soak", "--duration", seconds]) == 0
    out = capsys.readouterr().out
    assert "tracking error max - rad, RMS - rad" in out and "rho| - once settled" in out


@pytest.mark.parametrize("options, folder", [
    ([], "results/paper-table2"),
    (["--controller", "hrftc"], "results/paper-table2-hrftc"),
    (["--controller", "hrftc", "--estimator", "jukf"], "results/paper-table2-hrftc-jukf"),
    (["--estimator", "ukf", "--backend", "symbolic", "--seed", "5"],
     "results/paper-table2-ukf-symbolic-seed5"),
])
def test_a_run_of_another_setup_gets_its_own_default_folder(options, folder):
    """Issue 18: results/<scenario>/ was replaced when only the controller or the estimator
    changed; the default folder now names what differs from the defaults."""
    from hrftc_gen.cli import default_run_folder, parser

    args = parser().parse_args(["simulate", "--scenario", "paper-table2", *options])
    assert default_run_folder("paper-table2", args) == folder


def test_help_names_every_packaged_scenario_and_campaign(capsys):
    from hrftc_gen.studies.campaign import PACKAGED_CAMPAIGNS
    from hrftc_gen.run.scenario import PACKAGED

    for command, names in (("simulate", PACKAGED), ("campaign", PACKAGED_CAMPAIGNS)):
        with pytest.raises(SystemExit):
            main([command, "--help"])
        text = "".join(capsys.readouterr().out.split())  # argparse wraps lines, at hyphens too
        assert all(name in text for name in names), (command, text)


def test_verify_reads_its_folder_from_folder_and_out_is_an_alias():
    from hrftc_gen.cli import parser

    for option in ("--folder", "--out"):
        assert parser().parse_args(["verify", option, "gen"]).folder == "gen"


def test_bench_says_what_it_could_not_measure(monkeypatch):
    """`bench` dropped filterpy's rows (the headline ratio) silently without `.[bench]`."""
    from hrftc_gen.studies import bench

    monkeypatch.setattr(bench, "FILTERPY_INSTALLED", False)
    monkeypatch.setattr(bench.shutil, "which", lambda name: None)
    missing = bench.not_measured()
    assert any("filterpy is not installed (pip install '.[bench]')" in m for m in missing)
    assert any("valgrind is not installed" in m for m in missing)


def test_the_first_build_says_it_is_compiling(generated_copy, tmp_path, monkeypatch, capsys):
    """The first `simulate` stalled about a minute, silently, while it built the C."""
    from hrftc_gen.emit import build

    def pretend(folder, command, target):  # no compiler run: the message is what is tested
        target.write_bytes(b"")
    monkeypatch.setattr(build, "run_compiler", pretend)
    build.compile_shared_library(generated_copy, tmp_path / "cache")
    err = capsys.readouterr().err
    assert err.startswith("hrftc-gen: compiling ") and "once per configuration" in err
    build.compile_shared_library(generated_copy, tmp_path / "cache")  # built: nothing said
    assert capsys.readouterr().err == ""
