"""verify: the generated C agrees with the symbolic model, and a change in the C is caught."""

import hashlib
import json
import re

import numpy as np
import pytest

from hrftc_gen.cli import main
from hrftc_gen.errors import InputError
from hrftc_gen.verify import TOLERANCE, reference_trajectory, verify_folder


def test_verify_cli_passes_on_committed_code(committed_generated, capsys):
    assert main(["verify", "--out", str(committed_generated)]) == 0
    out = capsys.readouterr().out
    assert "1000 random points and the samples of a 10 s trajectory" in out
    assert re.search(r"all \d+ functions agree", out)


def test_verify_json_report(committed_generated, capsys):
    assert main(["verify", "--out", str(committed_generated), "--samples", "50", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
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


def test_verify_catches_a_perturbed_source(committed_generated, generated_copy, capsys):
    # Same process as a passing run: a stale library under the same name would hide the change.
    assert verify_folder(committed_generated, samples=20).passed
    _perturb_first_literal_of(generated_copy, "mass_matrix", rehash=True)
    report = verify_folder(generated_copy, samples=20)
    failed = {row.name for row in report.functions if not row.passed}
    assert failed == {"mass_matrix"}
    row = next(r for r in report.functions if r.name == "mass_matrix")
    assert row.max_abs_diff > 1e-12 and "D[" in row.worst and "symbolic" in row.worst
    assert main(["verify", "--out", str(generated_copy), "--samples", "20"]) == 1
    out = capsys.readouterr().out
    assert "mismatch in mass_matrix" in out and re.search(r"1 of \d+ functions differ", out)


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
