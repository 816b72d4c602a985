"""Monte-Carlo campaigns: the spec's one-line errors, the same table wherever the chunks run,
resuming after a kill, and the report."""

import os
import signal
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np
import pytest

from hrftc_gen.studies.campaign import (FAMILY_COLUMNS, TABLE_FILE, load_spec, read_table,
                                        run_campaign, spec_from_dict)
from hrftc_gen.cli import main
from hrftc_gen.errors import InputError
from hrftc_gen.tomlfile import tomllib  # tomli before Python 3.11

TINY = """
name = "tiny"
base = "paper-table2"
duration = 1.0
warmup = 0.3
controllers = ["hrftc", "hinf"]
repeats = 2
seed = 5
chunk = 3
threshold = 0.04
metrics = ["detection", "estimation", "false_alarm", "tracking", "torque", "recovery"]
[grid]
actuator = [1, 2]
loss = [0.0, 0.5]
[random]
fault_time = [0.5, 0.7]
measurement = [1e-6, 1e-4]
"""


@pytest.fixture(scope="module")
def tiny_spec(tmp_path_factory):
    path = tmp_path_factory.mktemp("spec") / "tiny.toml"
    path.write_text(TINY)
    return path


@pytest.fixture(scope="module")
def reference_run(tiny_spec, tmp_path_factory):
    """The tiny campaign run here, chunk after chunk: what every other way must reproduce."""
    out = tmp_path_factory.mktemp("local") / "tiny"
    return out, run_campaign(load_spec(tiny_spec), out, workers=1, progress=False).read_text()


@pytest.fixture(scope="module")
def reference_table(reference_run):
    return reference_run[1]


def test_a_spec_counts_its_runs_and_draws_reproducibly(tiny_spec):
    spec = load_spec(tiny_spec)
    assert (spec.runs, spec.chunks, spec.grid_points) == (16, 6, 4)
    assert spec.values(3) == spec.values(3) and spec.values(3) != spec.values(4)
    seed, values = spec.values(5)  # grid point 2: actuator 2, loss 0
    assert values["actuator"] == 2 and values["loss"] == 0.0
    assert 0.5 <= values["fault_time"] <= 0.7 and 1e-6 <= values["measurement"] <= 1e-4
    assert values["process"] == 1e-5  # not an axis of this spec: the default


def test_packaged_specs_load():
    spec = load_spec("robustness-small")
    assert 1000 <= spec.runs <= 5000 and spec.controllers == ("hrftc", "hinf")
    assert load_spec("paper-noise").runs == 1200
    with pytest.raises(InputError, match="no such campaign spec"):
        load_spec("robustness-huge")


@pytest.mark.parametrize("change, fragment", [
    ({"colour": "red"}, "unknown key 'colour'"),
    ({"grid": {"loss": []}}, "grid.loss: expected a list of 1 to 10000 finite numbers"),
    ({"random": {"fault_time": [0.7, 0.5]}}, "random.fault_time: expected [low, high] with low <= high"),
    ({"repeats": -3}, "repeats: expected an integer in 1..1000000"),
    ({"chunk": 0}, "chunk: expected an integer in 1..4096"),
    ({"controllers": ["hrftc", "pid"]}, "controllers: expected a non-empty list of distinct names"),
    ({"random": {"loss": [0.1, 0.2]}}, "loss: in both [grid] and [random]"),
    ({"grid": {"actuator": [4]}}, "grid.actuator: expected a list of 1 to 10000 finite numbers each >= 1 <= 3"),
    ({"random": {"measurement": [0.0, 1e-4]}}, "random.measurement"),
    ({"random": {"bogus": [0, 1]}}, "unknown key 'random.bogus'"),
])
def test_bad_spec_is_one_line_naming_the_key(change, fragment):
    data = tomllib.loads(TINY)
    for key, value in change.items():
        data[key] = {**data.get(key, {}), **value} if isinstance(value, dict) else value
    with pytest.raises(InputError) as error:
        spec_from_dict(data, "my.toml")
    message = str(error.value)
    assert fragment in message and message.startswith("my.toml: ") and "\n" not in message


def test_bad_spec_on_the_command_line_writes_nothing(tmp_path, capsys):
    spec = tmp_path / "bad.toml"
    spec.write_text(TINY.replace("repeats = 2", "repeats = -1"))
    out = tmp_path / "out"
    assert main(["campaign", "--spec", str(spec), "--out", str(out)]) == 2
    error = capsys.readouterr().err.strip()
    assert error.count("\n") == 0 and "repeats: expected an integer" in error
    assert not out.exists()


def test_a_folder_of_another_campaign_is_refused(tiny_spec, reference_run):
    other = replace(load_spec(tiny_spec), seed=6)
    with pytest.raises(InputError, match="holds another campaign"):
        run_campaign(other, reference_run[0], workers=1, progress=False)


def test_process_pool_gives_the_same_table(tiny_spec, reference_table, tmp_path):
    table = run_campaign(load_spec(tiny_spec), tmp_path / "pool", workers=2, progress=False)
    assert table.read_text() == reference_table


def test_dask_cluster_gives_the_same_table(tiny_spec, reference_table, tmp_path):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        table = run_campaign(load_spec(tiny_spec), tmp_path / "dask",
                             scheduler=cluster.scheduler_address, progress=False)
    assert table.read_text() == reference_table


def test_killed_campaign_resumes_without_redoing_chunks(tiny_spec, reference_table, tmp_path):
    out = tmp_path / "killed"
    command = [sys.executable, "-m", "hrftc_gen.cli", "campaign", "--spec", str(tiny_spec),
               "--out", str(out), "--workers", "1", "--no-progress"]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    chunks = out / "chunks"
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and len(list(chunks.glob("*.csv"))) < 2:
        time.sleep(0.05)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    before = {p.name: p.stat().st_mtime_ns for p in chunks.glob("*.csv")}
    assert 2 <= len(before) < 6 and not (out / TABLE_FILE).exists()
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    assert not list(out.rglob("*.partial"))  # a chunk killed while written is not kept
    after = {p.name: p.stat().st_mtime_ns for p in chunks.glob("*.csv")}
    assert len(after) == 6 and all(after[name] == stamp for name, stamp in before.items())
    assert (out / TABLE_FILE).read_text() == reference_table


def test_report_draws_the_maps_and_the_summary(reference_run):
    out = reference_run[0]
    assert main(["campaign", "report", str(out)]) == 0
    report = out / "report"
    names = {p.name for p in report.iterdir()}
    assert {"detection-delay.png", "estimation-error.png", "false-alarms.png", "tracking.png",
            "torque-smoothness.png", "recovery.png", "effort.png", "summary.md"} <= names
    summary = (report / "summary.md").read_text()
    assert "| actuator | loss | runs | detected |" in summary and "hinf" in summary
    table = read_table(out / TABLE_FILE)
    assert len(table["run"]) == 16 and np.all(table["finite"] == 1)
    faulted = table["loss"] > 0
    assert np.all(np.isnan(table["fault_time"][~faulted]))
    assert np.all(np.isnan(table["detection_delay"][~faulted]))
    # the torque's sample-to-sample share before and from the fault, its effort after it
    assert np.all(table["torque_sample_to_sample_before"] > 0)
    assert np.all(table["torque_sample_to_sample_after"][faulted] > 0)
    assert np.all(np.isnan(table["torque_sample_to_sample_after"][~faulted]))
    assert np.all(table["effort_second_after"][faulted] > 0)
    assert np.all(np.isnan(table["recovery_time"][~faulted]))
    assert "sample-to-sample part after the fault" in summary


@pytest.fixture
def tiny_family(tmp_path):
    spec = tmp_path / "family.toml"
    spec.write_text('extends = "generalisation-tuning"\nname = "tiny-family"\nduration = 4.0\n'
                    'repeats = 4\nchunk = 4\n[family]\nfaults = [1, 3]\ntogether = 0.5\n')
    return spec


def test_a_family_campaign_has_a_row_per_run_and_actuator_and_its_report(tiny_family, tmp_path):
    spec = load_spec(tiny_family)
    assert spec.family is not None and spec.runs == 8  # 4 draws, hrftc and feedforward
    assert spec.base.duration == 4.0 and spec.seed == load_spec("generalisation-tuning").seed
    out = tmp_path / "run"
    assert main(["campaign", "--spec", str(tiny_family), "--out", str(out), "--workers", "1",
                 "--no-progress"]) == 0
    table = read_table(out / TABLE_FILE)
    assert tuple(next(iter([(out / TABLE_FILE).read_text().split("\n")[0].split(",")]))) \
        == FAMILY_COLUMNS
    assert len(table["run"]) == 24 and set(table["actuator"]) == {1.0, 2.0, 3.0}
    faulted = table["loss"] > 0
    assert faulted.any() and np.all(table["excitation_50ms"][faulted] >= 0)
    assert np.all(table["excitation_1s"][faulted] >= table["excitation_50ms"][faulted])
    assert np.all(np.isnan(table["excitation_50ms"][~faulted]))
    assert np.all((table["fault_time"][faulted] >= 2.2) & (table["fault_time"][faulted] <= 3.0))
    # Draws are the spec's: the same runs whatever the chunking.
    again = tmp_path / "again"
    assert main(["campaign", "--spec", str(tiny_family), "--out", str(again), "--workers", "2",
                 "--no-progress"]) == 0
    assert (again / TABLE_FILE).read_bytes() == (out / TABLE_FILE).read_bytes()
    # A family campaign resumes in its own folder (its record reads back as written).
    chunk = sorted((out / "chunks").iterdir())[0]
    chunk.unlink()
    assert main(["campaign", "--spec", str(tiny_family), "--out", str(out), "--workers", "1",
                 "--no-progress"]) == 0
    assert (again / TABLE_FILE).read_bytes() == (out / TABLE_FILE).read_bytes()
    assert main(["campaign", "report", str(out)]) == 0
    names = {p.name for p in (out / "report").iterdir()}
    assert {"detection-vs-excitation.png", "summary.md", "summary.json"} <= names
    assert "visible faults detected within 50 ms" in (out / "report" / "summary.md").read_text()


@pytest.mark.parametrize("family, fragment", [
    ("harmonics = [0, 4]", "family.harmonics: expected [least, most] with 1 <= least"),
    ("together = 0.7\nshortly = 0.5", "expected probabilities summing to at most 1"),
    ("fault_after = 9.0", "expected a fault window inside the run"),
    ("loss = [0.5, 0.1]", "family.loss: expected [low, high] with low <= high"),
    ("process = [0.0, 1e-4]", "family.process: expected [low, high] with 0 < low"),
    ("unknown = 1", "unknown key 'family.unknown'"),
])
def test_bad_family_tables_are_one_line_errors(family, fragment, tmp_path):
    spec = tmp_path / "bad.toml"
    spec.write_text(f'extends = "generalisation"\n[family]\n{family}\n')
    with pytest.raises(InputError) as error:
        load_spec(spec)
    assert fragment in str(error.value) and "\n" not in str(error.value)


def test_a_spec_that_extends_itself_is_refused(tmp_path):
    (tmp_path / "a.toml").write_text('extends = "b.toml"\n')
    (tmp_path / "b.toml").write_text('extends = "a.toml"\n')
    with pytest.raises(InputError, match="leads back to itself"):
        load_spec(tmp_path / "a.toml")


def test_the_packaged_family_splits_tuning_from_validation_seeds():
    pairs = [("generalisation", "generalisation-tuning"),
             ("generalisation-healthy", "generalisation-healthy-tuning")]
    seeds = {load_spec(name).seed for pair in pairs for name in pair}
    assert len(seeds) == 4  # four disjoint random streams
    for validation, tuning in pairs:
        assert load_spec(validation).family == load_spec(tuning).family
    assert load_spec("generalisation-healthy").family.faults == (0, 0)
    assert load_spec("generalisation-glitches").family.glitches == (0, 3)


def test_a_recovery_that_never_comes_is_counted_and_a_fault_past_the_end_is_empty(tmp_path):
    # A fault within 0.2 s of the end cannot stay recovered for 0.2 s: never (inf), and the
    # report says how many; a fault after the last sample is a row with empty cells.
    for name, duration, fault_time in (("late", 3.0, 2.9), ("past", 2.5004, 2.5003)):
        spec = tmp_path / f"{name}.toml"
        spec.write_text(f'name = "{name}"\nbase = "paper-table2"\nduration = {duration}\n'
                        'controllers = ["ntsm-ftc"]\nrepeats = 1\nseed = 3\nthreshold = 0.045\n'
                        'metrics = ["torque", "recovery"]\n[grid]\nactuator = [1]\n'
                        f'loss = [0.9]\nfault_time = [{fault_time}]\n')
        out = tmp_path / name
        run_campaign(load_spec(spec), out, workers=1, progress=False)
        table = read_table(out / TABLE_FILE)
        assert main(["campaign", "report", str(out)]) == 0
        summary = (out / "report" / "summary.md").read_text()
        if name == "late":
            assert np.isinf(table["recovery_time"][0]) and table["effort_second_after"][0] > 0
            assert "(1 never)" in summary
        else:
            assert np.isnan(table["recovery_time"][0]) and np.isnan(table["peak_torque_after"][0])
