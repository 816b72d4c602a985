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

from hrftc_gen.campaign import (TABLE_FILE, load_spec, read_table, run_campaign, spec_from_dict)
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
    ({"repeats": -3}, "repeats: expected an integer in 1..100000000"),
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
            "summary.md"} <= names
    summary = (report / "summary.md").read_text()
    assert "| actuator | loss | runs | detected |" in summary and "hinf" in summary
    table = read_table(out / TABLE_FILE)
    assert len(table["run"]) == 16 and np.all(table["finite"] == 1)
    faulted = table["loss"] > 0
    assert np.all(np.isnan(table["fault_time"][~faulted]))
    assert np.all(np.isnan(table["detection_delay"][~faulted]))


def test_calibrate_on_a_campaign_sets_the_threshold_and_prices_it(tiny_spec, tmp_path, capsys):
    from hrftc_gen.calibrate import threshold_from_peaks

    out = tmp_path / "detector.json"
    assert main(["calibrate", "--campaign", str(tiny_spec), "--campaign-out",
                 str(tmp_path / "cal"), "--out", str(out), "--workers", "1",
                 "--no-progress"]) == 0
    result = __import__("json").loads(out.read_text())
    free = read_table(tmp_path / "cal" / "fault-free" / TABLE_FILE)
    assert np.all(free["loss"] == 0) and len(free["run"]) == 2  # the spec's 2 draws, no fault
    expected = threshold_from_peaks(free["peak_residual_healthy"], 0.001, 1.5)["threshold"]
    assert result["threshold"] == expected
    faulty = read_table(tmp_path / "cal" / "faulty" / TABLE_FILE)
    assert np.all(faulty["loss"] == 0.5) and result["faulty"]["runs"] == len(faulty["run"]) == 4
    assert result["faulty"]["missed"] == int(np.sum(np.isnan(faulty["detection_delay"])))
    assert "faulty runs: missed" in capsys.readouterr().out
