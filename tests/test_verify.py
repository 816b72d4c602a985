"""verify: the generated C agrees with the symbolic model, and a change in the C is caught."""

import hashlib
import json
import re

import numpy as np
import pytest

from hrftc_gen.cli import main
from hrftc_gen.errors import InputError
from hrftc_gen.symbolic import contract as accepted
from hrftc_gen.emit.verify import (INPUT_RANGE, NONFINITE_INPUT, TOLERANCE, contract_verdict,
                                 format_report, reference_trajectory, verify_folder)


@pytest.fixture(scope="module")
def committed_report(committed_generated):
    """verify of the committed folder, run once for the tests below (each run is the 10 s
    trajectory through every function and its symbolic twin: the suite's costliest step)."""
    return verify_folder(committed_generated, samples=50)


def test_verify_passes_on_committed_code(committed_report):
    report = json.loads(json.dumps(committed_report.as_dict()))  # what --json prints
    assert report["passed"] is True and report["tolerance"] == TOLERANCE
    rows = {row["name"]: row for row in report["functions"]}
    assert set(rows) >= {"mass_matrix", "bias", "dynamics", "plant_step", "dynamics_jac_x",
                         "dynamics_jac_tau", "dynamics_jac_rho"}
    for row in rows.values():
        if row["name"].startswith("hrftc_step"):  # the struct API: along the trajectory only
            assert row["samples"] == 10001
        else:
            assert row["samples"] in (50 + 10001, 50 + 10000)  # a filter's run has no step 0
        assert row["max_rel_diff"] <= TOLERANCE
    text = format_report(committed_report)
    assert "50 random points and the samples of a 10 s trajectory" in text
    assert re.search(r"all \d+ functions agree", text)


@pytest.mark.parametrize("as_json", [False, True])
def test_verify_cli_prints_the_report_and_exits_0(committed_generated, committed_report,
                                                  monkeypatch, capsys, as_json):
    """The command's own layer (arguments, printing, exit code) on the report above: the
    verification itself is the fixture's, not run again."""
    calls = []

    def verified(folder, samples, seed):
        calls.append((folder, samples, seed))
        return committed_report

    monkeypatch.setattr("hrftc_gen.emit.verify.verify_folder", verified)
    argv = ["verify", "--out", str(committed_generated), "--samples", "50"]
    assert main(argv + (["--json"] if as_json else [])) == 0
    assert calls == [(str(committed_generated), 50, 0)]
    out = capsys.readouterr().out
    if as_json:
        assert json.loads(out)["passed"] is True
    else:
        assert re.search(r"all \d+ functions agree", out)


def _perturb_first_literal_of(folder, function, *, rehash: bool):
    """Change one constant inside one generated function's body by one part in a billion;
    ``rehash``: and record the new file's hash in the manifest, as if it had been generated so
    (then only the numerical comparison can tell)."""
    path = folder / "hrftc_model_casadi.inc"
    text = path.read_text()
    start = text.index(f"/* hrftc_casadi_{function}:(")  # the body, under its C name
    literal = re.compile(r"=(-?\d\.\d{16}e[+-]\d\d);").search(text, start)
    changed = repr(float(literal.group(1)) * (1 + 1e-9))
    path.write_text(text[:literal.start(1)] + changed + text[literal.end(1):])
    if rehash:
        manifest = json.loads((folder / "manifest.json").read_text())
        manifest["files"][path.name] = hashlib.sha256(path.read_bytes()).hexdigest()
        (folder / "manifest.json").write_text(json.dumps(manifest))


def test_verify_catches_a_perturbed_source(committed_report, generated_copy, capsys):
    # Same process as a passing run: a stale library under the same name would hide the change.
    assert committed_report.passed
    _perturb_first_literal_of(generated_copy, "mass_matrix", rehash=True)
    report = verify_folder(generated_copy, samples=20, trajectory_duration=1.0)
    failed = {row.name for row in report.functions if not row.passed}
    assert failed == {"mass_matrix"}
    row = next(r for r in report.functions if r.name == "mass_matrix")
    assert row.max_abs_diff > 1e-12 and "D[" in row.worst and "symbolic" in row.worst
    _exits_1_printing(report, generated_copy, capsys, "mismatch in mass_matrix",
                      r"1 of \d+ functions differ")


def _exits_1_printing(report, folder, capsys, *patterns):
    """`hrftc-gen verify` on the report a test just computed: exit 1 and the patterns printed.
    (The report is handed to the command instead of computed again: a verify is the suite's
    costliest step, and what it computes is the test's own.)"""
    import hrftc_gen.emit.verify

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(hrftc_gen.emit.verify, "verify_folder", lambda folder, **_: report)
        assert main(["verify", "--folder", str(folder)]) == 1
    out = capsys.readouterr().out
    assert all(re.search(pattern, out) for pattern in patterns), out


def _rehash(folder, path):
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["files"][path.name] = hashlib.sha256(path.read_bytes()).hexdigest()
    (folder / "manifest.json").write_text(json.dumps(manifest))


def test_verify_checks_the_input_contract_of_every_entry_point(committed_report):
    contract = committed_report.contract
    assert contract.passed and contract.cases > 1000 and not contract.disagreements
    assert "every status the one the contract gives" in format_report(committed_report)


def test_verify_catches_a_widened_range_check(generated_copy, capsys):
    """A range check widened by hand (and the manifest re-hashed, so only behaviour can tell):
    the maths still agree, the contract does not."""
    path = generated_copy / "hrftc_controller.c"
    text = path.read_text()
    first = text.index("-10000.0, 10000.0")  # the first angle check: hrftc_all_inside, then
    line_end = text.index("\n", text.index("hrftc_check_range", first))  # hrftc_check_range
    widened = text[first:line_end].replace("-10000.0, 10000.0", "-20000.0, 20000.0")
    path.write_text(text[:first] + widened + text[line_end:])
    _rehash(generated_copy, path)
    report = verify_folder(generated_copy, samples=5, trajectory_duration=1.0)
    assert all(row.passed for row in report.functions) and not report.passed
    assert report.contract.disagreeing > 0
    assert "the contract says -6, the C returned 0" in report.contract.disagreements[0]
    _exits_1_printing(report, generated_copy, capsys, "contract mismatch: hrftc_")


def test_verify_refuses_a_source_file_its_manifest_does_not_list(generated_copy, capsys):
    (generated_copy / "hrftc_extra.c").write_text("int hrftc_extra(void) { return 0; }\n")
    assert main(["verify", "--out", str(generated_copy), "--samples", "5"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "hrftc_extra.c: a source file manifest.json does not list" in err
    assert not list(generated_copy.glob("*.so")) and not list(generated_copy.glob("*.o"))


def test_contract_verdict_mirrors_the_c_checks():
    angles = ((3, accepted.ANGLES),)
    assert contract_verdict(angles, [0.0, 1e4, -1e4]) == 0
    assert contract_verdict(angles, [0.0, np.nextafter(1e4, np.inf), 0.0]) == INPUT_RANGE
    assert contract_verdict(angles, [np.nan, 2e4, 0.0]) == NONFINITE_INPUT
    y = accepted.measurements(1, 1)
    assert contract_verdict(y, [np.nan, 0.0]) == 0 and contract_verdict(y, [np.inf, 0.0]) == NONFINITE_INPUT
    P = ((4, accepted.covariance(2)),)
    assert contract_verdict(P, [1.0, -1.0, -1.0, 1.0]) == 0
    assert contract_verdict(P, [1.0, 0.0, 0.0, -1e-300]) == INPUT_RANGE
    flag = ((1, accepted.FLAG),)
    assert contract_verdict(flag, [1.0]) == 0 and contract_verdict(flag, [0.5]) == INPUT_RANGE
    # single precision: the bounds are compared as floats, as the C does
    tiny = ((1, accepted.Accepted(1e-300, 1.0)),)  # 1e-300 is 0 as a float
    assert contract_verdict(tiny, [0.0], np.float32) == 0 and contract_verdict(tiny, [0.0]) != 0
    # which is why the threshold's least value is 1e-30: a float build refuses 0 too
    threshold = ((1, accepted.THRESHOLD),)
    assert contract_verdict(threshold, [0.0], np.float32) == INPUT_RANGE


def test_verify_reports_a_missing_folder(tmp_path, capsys):
    assert main(["verify", "--out", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err.strip()
    assert "no manifest.json" in err and "\n" not in err
    with pytest.raises(InputError):
        verify_folder(tmp_path)


def test_reference_trajectory_is_ten_seconds_and_excites_every_joint(arm):
    trajectory = reference_trajectory(arm)
    assert trajectory["x"].shape == (10001, 6)
    assert np.all(np.isfinite(trajectory["x"]))
    assert np.all(np.ptp(trajectory["theta"], axis=0) > 0.5)
    assert np.all(np.abs(trajectory["tau"]).max(axis=0) > 1.0)
    assert set(np.unique(trajectory["rho"][:, 2])) == {0.0, 0.9}


def test_the_reference_run_holds_a_light_wrist_as_it_holds_the_a465():
    """The 6-joint arm's last joint (1.2e-4 kg m²) under the reference run's PD gains swung
    ±60 rad/s from one sample to the next; scaled to its inertia it follows its sinusoid."""
    pytest.importorskip("adam", reason="adam-robotics (the urdf extra) is not installed")
    from pathlib import Path

    from hrftc_gen.symbolic.config import robot_from_file
    from hrftc_gen.symbolic.model import Discretisation

    path = Path(__file__).resolve().parents[1] / "hrftc_gen" / "robots" / "arm6.urdf"
    trajectory = reference_trajectory(robot_from_file(path).arm(Discretisation()), 2.0)
    assert np.abs(trajectory["omega"]).max() < 10.0
    assert np.all(np.ptp(trajectory["theta"], axis=0) > 0.3)


def test_verify_refuses_a_hand_edited_folder_before_compiling(committed_generated,
                                                              generated_copy, capsys):
    _perturb_first_literal_of(generated_copy, "mass_matrix", rehash=False)
    assert main(["verify", "--out", str(generated_copy), "--samples", "20"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "hrftc_model_casadi.inc: edited since it was generated" in err
    assert not list(generated_copy.glob("*.so")) and not list(generated_copy.glob("*.o"))
    original = (committed_generated / "hrftc_model_casadi.inc").read_bytes()
    (generated_copy / "hrftc_model_casadi.inc").write_bytes(original)
    (generated_copy / "hrftc_step.c").unlink()
    assert main(["verify", "--out", str(generated_copy)]) == 2
    assert "hrftc_step.c: missing" in capsys.readouterr().err


def test_single_precision_c_agrees_at_its_stated_tolerance(single_generated):
    """The float C against the symbolic model on the same rounded inputs: every function within
    1e-2 of its part's magnitude, the struct runs step by step, and the C really rounds as
    float does."""
    report = verify_folder(single_generated, samples=20, trajectory_duration=6.5)
    assert report.precision == "single" and report.tolerance == 1e-2
    assert report.passed, format_report(report)
    rows = {row.name: row for row in report.functions}
    assert {"hrftc_step", "hrftc_step_jukf", "ajukf_step"} <= set(rows)
    assert 1e-9 < rows["plant_step"].max_rel_diff < 1e-5  # float's rounding, not double's
    assert "largest in its part, struct runs step by step" in format_report(report)
    # an absolute difference of thousands, on values of millions, is shown with them
    assert "of |value| to" in format_report(report).splitlines()[1]
    assert all(row.largest_value >= row.max_abs_diff for row in report.functions)


def test_single_precision_scales_are_per_part_and_can_fail(default_config):
    """A P entry 2 % of P's largest entry off fails, 0.2 % passes; a loss-jump window's
    evidence G is measured against √J of its information, the rest of the memory per field."""
    from hrftc_gen.emit.registry import registry
    from hrftc_gen.emit.verify import compare, single_precision_scales

    entry = next(e for e in registry(default_config) if e.name == "ajukf_step")
    step, f = entry.filter, entry.function
    rng = np.random.default_rng(3)
    symbolic = [rng.normal(size=(4, f.numel_out(i))) for i in range(f.n_out())]
    layout = dict(step.stats_layout)
    stats = dict(zip(layout, np.split(symbolic[4], np.cumsum(list(layout.values()))[:-1], axis=1)))
    m, start = next((m, start) for m, start in step.window_starts if m == 2)
    windows = stats["windows"]
    windows[:] = 0.3
    windows[:, start + 2 + m:start + 2 + m + m * m] = np.diag([4e4, 9e4]).ravel()
    symbolic[4] = np.hstack(list(stats.values()))
    scales = single_precision_scales(entry, symbolic)
    first = sum(size for name, size in step.stats_layout[:list(layout).index("windows")])
    G = slice(first + start + 2, first + start + 2 + m)
    assert np.allclose(scales[4][:, G], 300.0)  # √9e4: G's spread, not its own 0.3
    assert np.allclose(scales[4][:, G.stop:G.stop + m * m], 9e4)  # J on its own
    assert np.allclose(scales[4][:, G.start - 2:G.start], 1.0)  # level, unseen: at least 1
    inputs = [np.zeros((4, f.numel_in(i))) for i in range(f.n_in())]
    status = np.zeros(4, dtype=int)
    for error, passes in ((0.02, False), (0.002, True)):
        c_out = [block.copy() for block in symbolic]
        c_out[1][2, 5] += error * scales[1][2, 5]
        row = compare(entry, inputs, c_out, status, symbolic, 1e-2, scales)
        assert row.passed is passes and "P_next[5] at sample 2" in row.worst
