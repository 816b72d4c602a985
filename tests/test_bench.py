"""The batch engine gives the sample-by-sample numbers; the benchmark's pieces measure what
they say; single precision really is single."""

import subprocess
from dataclasses import replace

import casadi as ca
import numpy as np
import pytest

from hrftc_gen.run.batch import BatchEngine
from hrftc_gen.studies.bench import HandWrittenA465, NumpyJointUKF, build_benchmark, footprint
from hrftc_gen.symbolic.model import A465, Discretisation
from hrftc_gen.emit.sx_emit import numpy_function
from hrftc_gen.run.scenario import load_scenario
from hrftc_gen.run.sim import batch_estimations, run_estimation, simulate_closed_loop


@pytest.fixture(scope="module")
def batch(default_config):
    return BatchEngine(default_config, threads=2)


def test_batch_closed_loop_is_the_sample_by_sample_run_bit_for_bit(default_config, batch):
    scenario = replace(load_scenario("paper-table2"), duration=3.5)
    fast = simulate_closed_loop(batch, default_config, scenario, "hrftc", "ajukf", 0.04)
    slow = simulate_closed_loop(batch.backend, default_config, scenario, "hrftc", "ajukf", 0.04)
    for name in ("x", "y", "tau"):
        assert np.array_equal(getattr(fast[0], name), getattr(slow[0], name)), name
    for name in ("x_hat", "P", "Q_hat", "R_hat", "nis", "guards", "jumps", "gated"):
        assert np.array_equal(getattr(fast[1], name), getattr(slow[1], name), equal_nan=True), name
    assert np.array_equal(fast[2].phi1, slow[2].phi1)
    assert fast[2].alarm[:, 0].any()  # the fault at 3 s was seen: the comparison covers it


def test_batch_filter_lanes_match_the_generated_step_call_by_call(default_config, batch):
    """Eleven runs (a full group of lanes and a partial one on each thread) through the lanes
    of the batch engine against the per-sample C calls: the same numbers to rounding (libm's
    sin and cos against glibc's vector ones, within 4 ulp; bit for bit without libmvec), the
    same loss jumps and gating, through paper-table2's first fault."""
    base = replace(load_scenario("paper-table2"), duration=3.3)
    scenarios = [replace(base, seed=s) for s in range(1, 12)]
    together = batch_estimations(batch, default_config, scenarios, "ajukf", lanes=True)
    for scenario, (truth, estimates) in zip(scenarios, together):
        alone_truth, alone, _ = run_estimation(batch.backend, default_config, scenario, "ajukf",
                                               backend="c", threshold=0.04)
        assert np.max(np.abs(truth.x - alone_truth.x)) <= 1e-11
        assert np.max(np.abs(estimates.x_hat - alone.x_hat)) <= 1e-10
        assert np.max(np.abs(estimates.P - alone.P)) <= 1e-10
        assert np.array_equal(estimates.jumps, alone.jumps)
        assert np.array_equal(estimates.gated, alone.gated)
        assert estimates.jumps[:, 0].any()  # the fault of joint 1 at 3 s is inside


def test_batch_closed_loop_lanes_match_the_call_by_call_loop(default_config, batch):
    """Nine closed loops (a full group of lanes and one more) through the vector loop against
    the call-by-call one: the same trajectory and estimates to rounding, the same alarms and
    switch, through paper-table2's first fault."""
    from hrftc_gen.run.sim import batch_closed_loops

    base = replace(load_scenario("paper-table2"), duration=3.3)
    scenarios = [replace(base, seed=s) for s in range(1, 10)]
    fast = batch_closed_loops(batch, default_config, scenarios, "hrftc", "ajukf", 0.04, lanes=True)
    exact = batch_closed_loops(batch, default_config, scenarios, "hrftc", "ajukf", 0.04)
    for (truth, estimates, log), (truth1, estimates1, log1) in zip(fast, exact):
        assert np.max(np.abs(truth.x - truth1.x)) <= 1e-10
        assert np.max(np.abs(estimates.x_hat - estimates1.x_hat)) <= 1e-9
        assert np.array_equal(log.alarm, log1.alarm) and log.alarm[:, 0].any()
        assert np.max(np.abs(log.phi1 - log1.phi1)) <= 1e-9


def test_batch_engine_refuses_arrays_of_the_wrong_shape(batch):
    with pytest.raises(ValueError, match=r"w of shape \(1, 5, 6\), expected \(1, 4, 6\)"):
        state = np.zeros((1, batch.loops["ajukf_step"].state_size))
        batch.run("ajukf_step", state, np.zeros((1, 6)), np.zeros((4, 3)),
                  np.zeros((1, 4, 3)), np.zeros((1, 5, 6)), np.zeros((1, 4, 6)))


def test_numpy_model_is_the_casadi_function(arm):
    rng = np.random.default_rng(0)
    x, tau, rho = rng.normal(size=(6, 19)), rng.normal(size=(3, 19)), rng.uniform(size=(3, 19))
    ours = np.array(numpy_function(arm.plant_step)(x, tau, rho)[0])
    assert np.array_equal(ours, np.asarray(arm.plant_step.map(19)(x, tau, rho)))


@pytest.mark.parametrize("integrator, substeps", [("rk4", 1), ("heun", 2)])
def test_hand_written_model_is_the_casadi_plant(integrator, substeps):
    """filterpy's comparator model, written out by hand, steps the arm as the CasADi plant does
    (within 1e-12 relative), whatever the scheme and substeps, so the comparison is on the
    same model."""
    arm = A465(discretisation=Discretisation(substeps=substeps))
    x, tau, rho = (ca.SX.sym(name, size) for name, size in (("x", 6), ("tau", 3), ("rho", 3)))
    plant = ca.Function("plant", [x, tau, rho], [arm.plant_step_expr(x, tau, rho, integrator)])
    hand = HandWrittenA465(arm, integrator)
    rng = np.random.default_rng(1)
    for _ in range(50):
        x, tau, rho = rng.normal(size=6), rng.normal(size=3), rng.uniform(size=3)
        x[3:] *= 100  # fast joints: the Coriolis terms matter
        expected = np.asarray(plant(x, tau, rho)).ravel()
        got = hand.plant_step(x, tau, rho)
        assert np.max(np.abs(got - expected)) <= 1e-12 * np.max(np.abs(expected))
        assert not np.array_equal(got, x)


def test_numpy_ukf_comparator_is_a_working_filter(default_config):
    """The comparator must be a real UKF: on a noise-free linear-measurement start it keeps the
    covariance symmetric positive definite and pulls the estimate to the measurement."""
    ukf = NumpyJointUKF(default_config)
    x, P = np.zeros(9), 10.0 * np.eye(9)
    y = np.full(6, 0.1)
    for _ in range(20):
        x, P = ukf.step(x, P, 1e-10 * np.eye(9), 1e-4 * np.eye(6), np.zeros(3), y)
    assert np.all(np.linalg.eigvalsh(0.5 * (P + P.T)) > 0)
    assert abs(x[0] - 0.1) < 1e-2


@pytest.fixture(scope="module")
def bench_program(committed_generated, tmp_path_factory):
    """generated/bench_main.c built against the library at -O2, as the bench builds it."""
    return build_benchmark(committed_generated, tmp_path_factory.mktemp("bench"), ("-O2",), "O2",
                           callgraph=True)


def test_footprint_finds_no_allocator_and_reports_stack(bench_program, require_tool):
    require_tool("nm")
    report = footprint(bench_program)
    assert report["zero_heap"] and not report["heap_functions_called"]
    assert not any(name.startswith("hrftc_") for name in report["undefined_symbols"])
    assert "sin" in report["undefined_symbols"] or "sincos" in report["undefined_symbols"]
    assert report["max_stack_bytes"]["hrftc_step"] > report["sizeof"]["hrftc_output"]
    assert report["sizeof"]["hrftc_state"] > 8 * 300


def test_single_precision_emits_float(committed_generated, single_generated, single_example):
    assert "typedef float hrftc_real;" in (single_generated / "hrftc.h").read_text()
    assert "typedef double hrftc_real;" in (committed_generated / "hrftc.h").read_text()
    assert not (single_generated / "fuzz_main.c").exists()  # its range oracle works in double
    assert subprocess.run(["./hrftc_example"], cwd=single_example).returncode == 0


def test_benchmark_driver_times_and_counts_every_step(bench_program, require_tool):
    """bench_main.c's table names every step, and callgrind's count of one plant step lies
    where the machine-independent figure should (a few thousand instructions)."""
    import json

    from hrftc_gen.studies.bench import callgrind_instructions

    program = bench_program
    rows = [json.loads(line) for line in subprocess.run(
        [str(program), "50", "3"], capture_output=True, text=True, check=True).stdout.splitlines()]
    assert [r["name"] for r in rows] == ["plant_step", "ukf_step", "aukf_step", "jukf_step",
                                         "ajukf_step", "hrftc_step", "hrftc_step_jukf"]
    assert all(0 < r["ns_min"] <= r["ns_median"] for r in rows)
    assert subprocess.run([str(program), "--count", "no_such_step", "5"],
                          capture_output=True).returncode == 2
    require_tool("valgrind")
    count = callgrind_instructions(program, ["plant_step"], 50)["plant_step"]
    assert 1000 < count < 10000


COPY_PROGRAM = r"""
#include <stdlib.h>
#include <string.h>
static double state[2193], flat[2193];  /* a 6-joint arm's controller state: 17.5 KB */
int run_copy(long calls) {
  long k;
  for (k = 0; k < calls; ++k) {
    memcpy(flat, state, sizeof state);
    state[k % 2193] += flat[(k + 1) % 2193];
  }
  return (int)state[0];
}
int main(int argc, char** argv) { return argc == 4 ? run_copy(atol(argv[3])) * 0 : 2; }
"""


def test_callgrind_counts_a_large_copy_as_the_loop_it_is_elsewhere(tmp_path, require_tool):
    """glibc copies 17.5 KB with one rep movsb, which callgrind counts once per byte; bench
    counts with the threshold for it raised: a copy is about 1,700 instructions, not 17,500."""
    from hrftc_gen.studies.bench import callgrind_instructions

    require_tool("valgrind")
    source = tmp_path / "copy.c"
    source.write_text(COPY_PROGRAM)
    program = tmp_path / "copy"
    subprocess.run(["cc", "-O2", str(source), "-o", str(program)], check=True)
    assert callgrind_instructions(program, ["copy"], 100)["copy"] < 5000


def test_step_time_spread_times_every_kind_of_closed_loop_input(committed_generated, tmp_path):
    """bench's data-independence figure: the fuzz driver, built without sanitizers, times each
    struct API call over its closed loops (no assertion on the times: the machine is noisy;
    `hrftc-gen bench` prints the worst/median ratio)."""
    from hrftc_gen.studies.bench import step_time_spread

    rows = step_time_spread(committed_generated, tmp_path, 300)
    assert [r["name"] for r in rows] == ["hrftc_step", "hrftc_step_jukf"]
    for row in rows:
        assert row["calls"] == 300 and 0 < row["median_ns"] <= row["worst_ns"]
        assert isinstance(row["worst_kind"], str) and row["worst_kind"]
