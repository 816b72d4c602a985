"""Long `simulate` runs in bounded memory: the run streamed chunk by chunk gives the whole run's
file and summary, a run the C refuses stops with its reason, and what a run keeps of its
samples does not grow with its length."""

import json
import re
from dataclasses import replace

import numpy as np
import pytest

from hrftc_gen.run.batch import BatchEngine
from hrftc_gen.cli import main
from hrftc_gen.run.scenario import Fault, NoisePhase, Scenario, SensorEvent, load_scenario
from hrftc_gen.run import sim

THRESHOLD = 0.045


@pytest.fixture(scope="module")
def batch(default_config):
    return BatchEngine(default_config, threads=2)


@pytest.fixture(scope="module")
def glitchy():
    """4 s of paper-table2's reference with a fault, a repair, two noise phases and a sensor
    stuck across the chunk boundaries of the tests' 700-sample chunks (a batch block cannot
    start inside it: those chunks run call by call)."""
    return replace(load_scenario("paper-table2"), name="glitchy", duration=4.0, seed=5,
                   faults=(Fault(1, 2.2, 0.4), Fault(1, 3.3, 0.0), Fault(3, 2.6, 0.6)),
                   noise=(NoisePhase(0.0, 1e-5, 1e-5), NoisePhase(2.8, 1e-6, 1e-4)),
                   sensors=(SensorEvent("stuck", 1, 1.3, 0.9), SensorEvent("dropout", 5, 2.0, 0.1),
                            SensorEvent("spike", 2, 2.4, 0.05, 0.03)))


@pytest.mark.parametrize("law", ["feedforward", "hrftc"])
def test_a_streamed_run_writes_the_file_and_summary_of_the_whole_run(batch, default_config,
                                                                      glitchy, tmp_path, law):
    """The chunked writer against the run held whole (the batch engine in one block, the file
    and summary of its arrays): trajectory.csv byte for byte, summary.json value for value."""
    if law == "feedforward":
        truth, estimates, summary = sim.run_estimation(batch, default_config, glitchy, "ajukf",
                                                       backend="c", threshold=THRESHOLD)
        log, alarm = None, sim.alarms(estimates, truth.t, THRESHOLD, glitchy.detector.warmup)
    else:
        truth, estimates, log, summary = sim.run_closed_loop(
            batch, default_config, glitchy, law, "ajukf", backend="c", threshold=THRESHOLD)
        alarm = log.alarm
    streamed = sim.simulate_to_folder(batch, default_config, glitchy, law, "ajukf", THRESHOLD,
                                      backend="c", out_dir=tmp_path / "run", plots=False,
                                      chunk=700)
    whole = sim.trajectory_csv(truth, estimates, alarm, None if log is None else log.phi1)
    assert (tmp_path / "run" / "trajectory.csv").read_bytes() == whole
    assert json.loads((tmp_path / "run" / "summary.json").read_text()) == streamed == summary
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == ["summary.json",
                                                                    "trajectory.csv"]
    if log is not None:  # the chunks cover the run's recoveries and switches
        assert all(f["recovery_time"] is not None for f in summary["control"]["faults"][:1])
        assert summary["control"]["switch_to_ftc"]


def test_the_summarys_sums_medians_and_windows_are_numpys_whole_array_ones():
    """Each streamed reduction, fed in uneven parts, against NumPy on the whole array, bit for
    bit: the pairwise sum, column sums, the trailing RMS, the "same" moving mean, the median."""
    rng = np.random.default_rng(3)
    values = rng.standard_normal((30_011, 3)) ** 2 * 1e-4
    cuts = [0, 1, 7, 700, 4096, 4103, 17_000, 30_011]
    parts = [values[a:b] for a, b in zip(cuts, cuts[1:])]

    planned = sim._PlannedSum(values.size)
    rows = np.zeros(3)
    trailing = sim._TrailingRms(100)
    moving = sim._MovingMean(100)
    spilled = sim._SpilledValues(None)
    levels, means = [], np.full(values.shape, np.nan)
    for part in parts:
        planned.add(part)
        rows = sim._add_rows(rows, part)
        levels.append(trailing.add(part[:, 0]))
        first, given = moving.add(part)
        means[first:first + len(given)] = given
        spilled.append(levels[-1])
    first, given = moving.finish()
    means[first:] = given
    assert planned.total() == np.sum(values)
    assert np.array_equal(rows, np.sum(values, axis=0))
    assert np.array_equal(np.concatenate(levels), sim.trailing_rms(values[:, 0], 100))
    squares = np.concatenate([[0.0], np.cumsum(values[:, 0] ** 2)])  # the whole array's way
    k = np.arange(1, len(values) + 1)
    lo = np.maximum(0, k - 100)
    assert np.array_equal(np.concatenate(levels), np.sqrt((squares[k] - squares[lo]) / (k - lo)))
    kernel = np.ones(100) / 100
    assert np.array_equal(means, np.stack([np.convolve(c, kernel, "same") for c in values.T], 1))
    level = np.concatenate(levels)
    for start in (0, 1, 2000):  # an even and an odd count
        assert spilled.median(start) == np.median(level[start:])
    bound = float(np.median(level))
    ok = level <= bound
    expected = next(k for k in range(500, len(ok)) if ok[k:k + 200].all() and k + 200 <= len(ok))
    assert spilled.first_run(500, bound, 200) == expected
    short = sim._PlannedSum(10)  # a run that stopped early: what did not come counts 0
    short.add(np.arange(4.0))
    assert short.total() == 6.0 and short.count == 4


def test_the_figures_copy_keeps_each_buckets_extremes_in_at_most_its_points():
    rng = np.random.default_rng(4)
    t = np.arange(50_001) * 1e-3
    values = rng.standard_normal((len(t), 2))
    values[31_234, 1] = 40.0  # a spike plain decimation would likely drop
    envelope = sim.Envelope(len(t), points=1000)
    for first in range(0, len(t), 777):
        envelope.add(t[first:first + 777], values[first:first + 777])
    kept_t, kept = envelope.curves()
    assert len(kept) <= 1000 and np.all(np.diff(kept_t, axis=0) >= 0)
    assert np.array_equal(kept.max(axis=0), values.max(axis=0))
    assert np.array_equal(kept.min(axis=0), values.min(axis=0))
    assert kept_t[np.argmax(kept[:, 1]), 1] == t[31_234]
    whole = sim.Envelope(len(t), points=len(t))  # a run within the points: kept whole
    whole.add(t, values)
    assert np.array_equal(whole.curves()[1], values)


def test_a_run_whose_open_loop_angle_leaves_the_range_stops_with_its_reason(
        batch, default_config, tmp_path, monkeypatch, capsys):
    """Open loop on the feed-forward torque, joint 1 turns freely and its angle grows without
    bound; the C accepts angles within ±1e4 rad (hrftc_gen/symbolic/contract.py). Started 0.1 rad short
    of it at 5 rad/s, the run reaches it within 20 samples: it stops there (before: a
    traceback, nothing written), writes the summary and trajectory of what it simulated with
    the reason, and `simulate` says so and exits 1."""
    scenario = Scenario("drifting", duration=1.0, x0=(9999.9, -0.5, -0.5, 5.0, -0.5, -0.5),
                        faults=(Fault(1, 0.0, 0.3),))
    summary = sim.simulate_to_folder(batch, default_config, scenario, "feedforward", "ajukf",
                                     THRESHOLD, backend="c", out_dir=tmp_path / "run",
                                     plots=True, chunk=8)
    stopped = summary["stopped"]
    assert stopped["status"] == -6 and 8 < stopped["sample"] < 40
    assert re.search(r"joint 1's angle is 1000\d\.\d+ rad, outside ±10000 rad", stopped["reason"])
    assert json.loads((tmp_path / "run" / "summary.json").read_text()) == summary
    rows = (tmp_path / "run" / "trajectory.csv").read_text().splitlines()
    assert len(rows) == 1 + stopped["sample"]  # the header and the samples simulated
    assert float(rows[-1].split(",")[1]) <= 1e4
    assert {p.name for p in (tmp_path / "run" / "figures").iterdir()} == {
        "losses.png", "position_error.png", "noise.png"}

    monkeypatch.setattr("hrftc_gen.run.scenario.load_scenario", lambda name, joints=3: scenario)
    out = tmp_path / "cli"
    assert main(["simulate", "--scenario", "drifting", "--no-plots", "--out", str(out)]) == 1
    printed = capsys.readouterr().out
    assert f"STOPPED at {stopped['time']:g} s of 1 s (sample {stopped['sample']})" in printed
    assert json.loads((out / "summary.json").read_text())["stopped"] == stopped


def _held_bytes(*objects) -> int:
    """The bytes of every NumPy buffer reachable from ``objects`` (a view counts its base's)."""
    seen, total, stack = set(), 0, list(objects)
    while stack:
        item = stack.pop()
        if id(item) in seen:
            continue
        seen.add(id(item))
        if isinstance(item, np.ndarray):
            base = item
            while isinstance(base.base, np.ndarray):
                base = base.base
            if id(base) not in seen or base is item:
                seen.add(id(base))
                total += base.nbytes
        elif isinstance(item, dict):
            stack.extend(item.values())
        elif isinstance(item, (list, tuple, set)):
            stack.extend(item)
        elif hasattr(item, "__dict__"):
            stack.extend(vars(item).values())
    return total


def test_what_a_run_keeps_does_not_grow_with_its_length(batch, default_config):
    """The recorder of a closed loop (its summary, the figures' curves, a law run beside it)
    holds no chunk but the one it is given, and no more at the end of a run four times as long:
    the memory of `simulate` does not grow with the run (its trajectory goes to disk)."""
    chunk, points = 500, 2000

    def largest_held(duration):
        scenario = replace(load_scenario("paper-table2"), duration=duration)
        samples = sim._steps(scenario, default_config.discretisation.Te) + 1
        summary = sim.RunSummary(scenario, default_config.discretisation.Te, backend="c",
                                 controller="hrftc", estimator="ajukf", threshold=THRESHOLD,
                                 closed_loop=True)
        curves = sim.FigureCurves(samples, points=points)
        beside = sim.FigureCurves(samples, comparison=True, points=points)
        other = sim.closed_loop_chunks(batch, default_config, scenario, "hinf", "ajukf",
                                       THRESHOLD, chunk, keep_states=False)
        largest = 0
        for part in sim.closed_loop_chunks(batch, default_config, scenario, "hrftc", "ajukf",
                                           THRESHOLD, chunk):
            assert len(part.truth.t) <= chunk
            summary.add(part, sim.chunk_alarms(part, THRESHOLD, scenario.detector.warmup))
            curves.add(part)
            beside.add(next(other))
            largest = max(largest, _held_bytes(summary, curves, beside))
        assert all(len(curves.curve(name)[0]) <= points for name in curves.envelopes)
        assert summary.result()["control"]["faults"][2]["recovery_time"] is not None
        return largest

    short, long = largest_held(8.0), largest_held(32.0)
    assert long <= 1.25 * short, (short, long)  # the curves' points: a little more of them
    assert long < 5e6, long  # the 32 s run's controller states alone are 108 MB
