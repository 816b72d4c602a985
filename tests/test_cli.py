"""The command line: sub-commands, exit codes, and nothing written on bad input."""

import shutil
import subprocess
import sys
import sysconfig

import pytest

from hrftc_gen.cli import main


def test_help_lists_the_commands():
    result = subprocess.run([sys.executable, "-m", "hrftc_gen.cli", "--help"],
                            capture_output=True, text=True, check=True)
    assert "generate" in result.stdout and "verify" in result.stdout


def test_console_script_is_installed():
    script = shutil.which("hrftc-gen", path=sysconfig.get_path("scripts"))
    assert script, "pip did not install the hrftc-gen console script"
    result = subprocess.run([script, "--version"], capture_output=True, text=True)
    assert result.returncode == 0 and result.stdout.startswith("hrftc-gen ")


def test_generate_writes_a_folder(tmp_path, capsys):
    out = tmp_path / "gen"
    assert main(["generate", "--out", str(out)]) == 0
    assert (out / "hrftc.h").is_file() and (out / "manifest.json").is_file()
    assert str(out) in capsys.readouterr().out


@pytest.mark.parametrize("text, fragment", [
    ("[parameters]\nb99 = 1.0\n", "unknown key 'parameters.b99'"),
    ("[parameters]\nb1 = 'heavy'\n", "parameters.b1: expected a finite number"),
    ("[discretisation]\nTe = 0.0\n", "discretisation.Te: expected a finite number >= 0.0001, <= 0.01"),
    ("[solver]\n", "unknown key 'solver'"),
    ("not toml at all", "not valid TOML"),
])
def test_bad_config_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys, text, fragment):
    config = tmp_path / "bad.toml"
    config.write_text(text)
    out = tmp_path / "gen"
    assert main(["generate", "--config", str(config), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert fragment in err and str(config) in err
    assert err.count("\n") == 1
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]


def test_bad_config_leaves_earlier_output_untouched(tmp_path, capsys):
    out = tmp_path / "gen"
    assert main(["generate", "--out", str(out)]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    config = tmp_path / "bad.toml"
    config.write_text("[parameters]\nb3 = -1e9\n")
    assert main(["generate", "--config", str(config), "--out", str(out)]) == 2
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_bad_samples_argument_exits_2(capsys):
    with pytest.raises(SystemExit) as stop:
        main(["verify", "--samples", "0"])
    assert stop.value.code == 2
    assert "expected an integer in 1..100000" in capsys.readouterr().err
