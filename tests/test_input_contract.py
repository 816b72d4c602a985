"""Issue 5, points 1 and 4: the input contract of every entry point, through ctypes and under
the sanitized fuzz driver."""

import ctypes
import json
import math
import re
import subprocess

import numpy as np
import pytest

from hrftc_gen.symbolic.controller import TRAJECTORY_START
from hrftc_gen.emit.registry import registry
from hrftc_gen.emit.verify import struct_types

INPUT_RANGE, NONFINITE_INPUT = -6, -2


@pytest.fixture(scope="module")
def entries(default_config):
    return {e.name: e for e in registry(default_config)}


def first_violation(segments, values) -> str | None:
    """Where ``values`` breaks the contract ``segments`` ((size, Accepted) pairs), or None:
    the contract read independently of the generated C's checks."""
    start = 0
    for size, accepted in segments:
        part = [float(v) for v in values[start:start + size]]
        for i, v in enumerate(part):
            where = f"[{start + i}] = {v!r}: expected {accepted.describe()}"
            if math.isnan(v) and accepted.nan_is_missing:
                continue
            if not math.isfinite(v) or not accepted.low <= v <= accepted.high:
                return where
            if accepted.choices and v not in accepted.choices:
                return where
        for i in range(accepted.square):
            if not part[i + accepted.square * i] >= 0:
                return f"[{start + i * (accepted.square + 1)}]: a negative variance"
        start += size
    return None


def test_verify_draws_only_what_the_contract_accepts(entries):
    rng = np.random.default_rng(3)
    for entry in entries.values():
        for name in entry.function.name_in():
            segments = entry.contract(name)
            assert sum(size for size, _ in segments) == entry.function.numel_in(
                entry.function.name_in().index(name))
            for row in entry.domain(name).sample(rng, 200):
                assert first_violation(segments, row) is None, (entry.name, name)


def test_header_states_the_contract(committed_generated, entries):
    header = (committed_generated / "hrftc.h").read_text()
    assert "HRFTC_ERR_INPUT_RANGE (-6)" in header
    assert "NaN marks a channel the sensor did not deliver" in header
    assert "the only member a rejected call writes" in header
    block = header[header.index("/* hrftc_plant_step:"):header.index("int hrftc_plant_step(")]
    assert re.search(r"in  x +\[6\]: \[0:3\] in \[-10000, 10000\]; \[3:6\] in \[-1000, 1000\]", block)


def _c(values):
    array = np.ascontiguousarray(values, dtype=float)
    return array, array.ctypes.data


def test_flat_entry_points_refuse_out_of_range_and_keep_their_outputs(c_engine):
    plant = c_engine.library.hrftc_plant_step
    plant.restype, plant.argtypes = ctypes.c_int, [ctypes.c_void_p] * 4
    cases = [((-0.5, 0, 0, 0, 0, 1e3 + 1), (0, 0, 0), INPUT_RANGE),
             ((0, 0, 0, 0, 0, np.inf), (0, 0, 0), NONFINITE_INPUT),
             ((0, np.nan, 0, 0, 0, 1e9), (0, 0, 0), NONFINITE_INPUT),
             ((0, 0, 0, 0, 0, 0), (0, 0, 2e3), INPUT_RANGE)]
    for x, rho, expected in cases:
        arrays = [np.array(v, dtype=float) for v in (x, (1, 2, 3), rho, np.full(6, 7.0))]
        assert plant(*[a.ctypes.data for a in arrays]) == expected
        assert np.all(arrays[-1] == 7.0)
    # The checks' fast path sums |v| over a segment: values each in range whose sum is not
    # must still be accepted (by the exact test behind it).
    arrays = [np.array(v, dtype=float) for v in ((9e3, -9e3, 9e3, 900, -900, 900), (1, 2, 3),
                                                 (0, 0, 0), np.full(6, 7.0))]
    assert plant(*[a.ctypes.data for a in arrays]) == 0
    assert np.all(np.isfinite(arrays[-1])) and not np.all(arrays[-1] == 7.0)


@pytest.fixture(scope="module")
def struct_api(c_engine, entries):
    step = entries["controller_step"].controller
    State, Output = struct_types(step)
    lib = c_engine.library
    lib.hrftc_init.restype = lib.hrftc_step.restype = ctypes.c_int
    lib.hrftc_init.argtypes = [ctypes.c_void_p, ctypes.c_void_p] + [ctypes.c_double] * 5 + [
        ctypes.c_int]
    lib.hrftc_step.argtypes = [ctypes.c_void_p] * 6
    return step, State, Output, lib


def _started(struct_api, steps=300):
    """A state after `steps` accepted samples of a still arm at -0.5 rad."""
    step, State, Output, lib = struct_api
    state, out = State(), Output()
    y0, p = _c(np.full(6, -0.5))
    assert lib.hrftc_init(ctypes.byref(state), p, *TRAJECTORY_START, 0) == 0
    rng = np.random.default_rng(1)
    zero = _c(np.zeros(3))
    ref = _c(np.full(3, -0.5))
    for _ in range(steps):
        y, py = _c(np.r_[np.full(3, -0.5), np.zeros(3)] + 3e-3 * rng.standard_normal(6))
        assert lib.hrftc_step(ctypes.byref(state), py, ref[1], zero[1], zero[1],
                              ctypes.byref(out)) == 0
    return state, out


@pytest.mark.parametrize("bad", ["y_inf", "y_huge", "ref_nan", "ref_huge", "state_law"])
def test_a_rejected_step_keeps_the_state_and_holds_a_safe_torque(struct_api, c_engine, bad):
    step, State, Output, lib = struct_api
    state, out = _started(struct_api)
    y = np.r_[np.full(3, -0.5), np.zeros(3)]
    ref, zero = np.full(3, -0.5), np.zeros(3)
    if bad == "y_inf":
        y[4] = -np.inf
    elif bad == "y_huge":
        y[0] = 2e4
    elif bad == "ref_nan":
        ref[1] = np.nan
    elif bad == "ref_huge":
        zero = np.array([0.0, 0.0, 5e4])
    elif bad == "state_law":  # a setting: never guessed, so the state is not recovered
        state.law[0] = 1.5
    before = bytes(state)
    flat = np.concatenate([np.ctypeslib.as_array(getattr(state, f.name)) for f in step.layout])
    logs_before = bytes(out)[ctypes.sizeof(ctypes.c_double) * 3:Output.rejections.offset]
    arrays = [_c(v) for v in (y, ref, np.zeros(3), zero)]
    for count in (1, 2, 3):  # consecutive rejections are counted
        status = lib.hrftc_step(ctypes.byref(state), *[p for _, p in arrays], ctypes.byref(out))
        assert status == (NONFINITE_INPUT if bad in ("y_inf", "ref_nan") else INPUT_RANGE)
        after = bytes(state)
        assert after[:State.rejections.offset] == before[:State.rejections.offset]
        assert state.rejections == count and out.rejections == count
        assert bytes(out)[24:Output.rejections.offset] == logs_before  # only tau was written
    if bad.startswith("state"):  # gravity compensation at the measured angles
        assert np.all(np.isfinite(out.tau)) and np.all(np.array(out.tau)[1:] != 0)
        fine = flat.copy()
        fine[step.offsets()["law"]] = 1.0  # hinf: the law's code compensates nothing
        fine[step.offsets()["x_hat"]][:6] = y
        (measured,) = c_engine.evaluate("controller_hold", fine)
        assert np.allclose(np.array(out.tau), measured, rtol=1e-9, atol=1e-9)
    else:  # gravity compensation of the last accepted estimate, as the generated hold says
        (hold,) = c_engine.evaluate("controller_hold", flat)
        assert np.array_equal(np.array(out.tau), hold) and np.all(hold[1:] != 0)
    if not bad.startswith("state"):
        y_good, ref_good = _c(np.r_[np.full(3, -0.5), np.zeros(3)]), _c(np.full(3, -0.5))
        z = _c(np.zeros(3))
        assert lib.hrftc_step(ctypes.byref(state), y_good[1], ref_good[1], z[1], z[1],
                              ctypes.byref(out)) == 0
        assert state.rejections == 0 and out.rejections == 0


def test_a_nan_measurement_is_a_dropout_not_a_rejection(struct_api):
    step, State, Output, lib = struct_api
    state, out = _started(struct_api)
    y, py = _c([-0.5, np.nan, -0.5, 0.0, 0.0, np.nan])
    ref, zero = _c(np.full(3, -0.5)), _c(np.zeros(3))
    count = np.array(state.gate_count)
    assert lib.hrftc_step(ctypes.byref(state), py, ref[1], zero[1], zero[1], ctypes.byref(out)) == 0
    assert list(out.gated) == [0, 2, 0, 0, 0, 2]
    assert np.array_equal(np.array(state.gate_count) - count, [0, 1, 0, 0, 0, 1])
    assert np.all(np.isfinite(out.tau)) and state.rejections == 0


def test_sanitized_fuzz_driver_finds_nothing(generated_copy, require_tool):
    """`make fuzz` builds generated/ with -fsanitize=address,undefined and drives every entry
    point: random and adversarial inputs, NULL pointers, aliasing, closed loops of hrftc_step
    with bad measurements, references and corrupted states (see fuzz_main.c)."""
    make = require_tool("make")
    result = subprocess.run([make, "-s", "-C", str(generated_copy), "fuzz", "FUZZ_CALLS=1100",
                             "FUZZ_SEED=5"], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-3000:]
    assert "FINDING" not in result.stderr and "runtime error" not in result.stderr
    assert result.stdout.rstrip().endswith("findings: 0")
    lines = result.stdout.splitlines()
    header = next(line for line in lines if line.startswith("entry point"))
    for status in ("nonfinite in", "nonfinite out", "invalid setting", "recovered"):
        assert f" {status}" in header, header  # was cut to 9 characters
    rows = {line.split()[0]: (line.split(), lines[i + 1]) for i, line in enumerate(lines[:-1])
            if line and not line.startswith(" ")}
    manifest = json.loads((generated_copy / "manifest.json").read_text())
    for name in [f["name"] for f in manifest["functions"]] + ["hrftc_init", "hrftc_step"]:
        assert name in rows and int(rows[name][0][1]) >= 9, name
    # Every kind of adversarial input reached the AJUKF step, and every kind of bad sample
    # the struct API.
    for name in ("ajukf_step", "hrftc_step"):
        counts = re.findall(r" (\d+)(?:,|$)", rows[name][1])
        assert len(counts) >= 10 and all(int(n) > 0 for n in counts), rows[name][1]
