"""Campaigns and what can go wrong around them: a chunk file cut short, edited or grown is run
again, never merged; a campaign killed with SIGKILL leaves no worker behind; a spec asking for
more runs (or a bigger chunk) than the tool can hold is one line before any work."""

import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest

from hrftc_gen.studies.campaign import (CHUNK_RUN_SECONDS, MAX_RUNS, PACKAGED_CAMPAIGNS, TABLE_FILE,
                                _die_with_parent, load_spec, merge_chunks, read_table,
                                run_campaign, spec_from_dict)
from hrftc_gen.errors import InputError
from hrftc_gen.tomlfile import tomllib  # tomli before Python 3.11

#: Four runs of 0.5 s in two chunks: the least that has a chunk to spoil and one to keep.
SMALLEST = """
name = "smallest"
duration = 0.5
warmup = 0.2
controllers = ["hrftc"]
repeats = 2
seed = 3
chunk = 2
threshold = 0.04
[grid]
actuator = [1]
loss = [0.0, 0.5]
[random]
fault_time = [0.3, 0.4]
"""


@pytest.fixture(scope="module")
def smallest(tmp_path_factory):
    """The spec's file, and its campaign run once in this process."""
    folder = tmp_path_factory.mktemp("smallest")
    path = folder / "smallest.toml"
    path.write_text(SMALLEST)
    out = folder / "run"
    run_campaign(load_spec(path), out, workers=1, progress=False)
    return path, out


def _header_only(chunk: Path) -> None:
    chunk.write_bytes(chunk.read_bytes().partition(b"\n")[0] + b"\n")


def _row_edited(chunk: Path) -> None:
    header, rows = chunk.read_text().split("\n", 1)
    first, rest = rows.split("\n", 1)
    cells = first.split(",")
    cells[3] = str(int(cells[3]) + 1)  # the seed: the same rows, other bytes
    chunk.write_text("\n".join([header, ",".join(cells), rest]))


def _row_added(chunk: Path) -> None:
    rows = chunk.read_text().split("\n")
    chunk.write_text("\n".join(rows[:-1] + [rows[-2], ""]))


def _checksum_lost(chunk: Path) -> None:
    chunk.with_suffix(".sha256").unlink()


@pytest.mark.parametrize("spoil, reason", [
    (_header_only, "0 of 2 rows"),
    (_row_edited, "its sha256 differs from the one recorded when it was written"),
    (_row_added, "3 of 2 rows"),
    (_checksum_lost, "no checksum recorded"),
], ids=["header only", "row edited", "row added", "no checksum"])
def test_a_spoilt_chunk_is_run_again_and_the_table_is_whole(smallest, tmp_path, capsys,
                                                            spoil, reason):
    spec_file, done = smallest
    spec = load_spec(spec_file)
    out = Path(shutil.copytree(done, tmp_path / "run"))
    kept, spoilt = out / "chunks" / "chunk-000000.csv", out / "chunks" / "chunk-000001.csv"
    written, kept_stamp = spoilt.read_bytes(), kept.stat().st_mtime_ns
    spoil(spoilt)
    (out / TABLE_FILE).unlink()
    capsys.readouterr()
    table = run_campaign(spec, out, workers=1, progress=False)
    assert capsys.readouterr().err == f"chunk 1: {reason}, re-running\n"
    assert spoilt.read_bytes() == written and kept.stat().st_mtime_ns == kept_stamp
    assert table.read_bytes() == (done / TABLE_FILE).read_bytes()
    assert len(read_table(table)["run"]) == spec.runs == 4


def test_a_chunk_spoilt_after_its_check_is_never_merged(smallest, tmp_path):
    spec_file, done = smallest
    out = Path(shutil.copytree(done, tmp_path / "run"))
    (out / TABLE_FILE).unlink()
    _row_added(out / "chunks" / "chunk-000001.csv")
    with pytest.raises(InputError, match=r"chunk-000001\.csv: 3 of 2 rows .*run the campaign"
                                         " again"):
        merge_chunks(out, load_spec(spec_file))
    assert not (out / TABLE_FILE).exists()


# -- a killed campaign's workers -------------------------------------------------------------


def _workers(parent: int) -> list[int]:
    """The processes ``parent`` forked (its children with its command line: not a compiler)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                status, command = (entry / "status").read_text(), (entry / "cmdline").read_bytes()
                ours = command == Path(f"/proc/{parent}/cmdline").read_bytes()
            except OSError:  # ended meanwhile
                continue
            if f"\nPPid:\t{parent}\n" in status and ours:
                found.append(int(entry.name))
    return found


def _alive(pid: int) -> bool:
    """Whether ``pid`` still runs (a zombie is dead, waiting only to be reaped)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


@pytest.mark.skipif(sys.platform != "linux", reason="workers die with the campaign on Linux")
def test_a_killed_campaign_leaves_no_worker_behind(tmp_path):
    spec = tmp_path / "slow.toml"  # 40 chunks of one run: longer than the test waits
    spec.write_text(SMALLEST.replace("repeats = 2", "repeats = 20").replace("chunk = 2",
                                                                            "chunk = 1"))
    command = [sys.executable, "-m", "hrftc_gen.cli", "campaign", "--spec", str(spec),
               "--out", str(tmp_path / "run"), "--workers", "2", "--no-progress"]
    campaign = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 120  # the first compile of the C engine included
        while len(workers) < 2 and time.monotonic() < deadline and campaign.poll() is None:
            workers = _workers(campaign.pid)
            time.sleep(0.02)
        assert len(workers) == 2, "the campaign never had its two workers"
        os.kill(campaign.pid, signal.SIGKILL)
        campaign.wait()
        deadline = time.monotonic() + 5
        while any(map(_alive, workers)) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not [pid for pid in workers if _alive(pid)]
    finally:
        for pid in [campaign.pid] + workers:  # ours: leave nothing on a shared machine
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
        campaign.wait()


@pytest.mark.skipif(sys.platform != "linux", reason="workers die with the campaign on Linux")
def test_a_worker_whose_campaign_is_gone_before_it_starts_exits():
    """The race: the campaign dies before the worker asks to die with it; the kill the kernel
    would send is then never sent, so the worker sees it has another parent and exits."""
    child = os.fork()
    if child == 0:
        try:
            _die_with_parent(parent=0)  # not its parent: as if reparented
        finally:
            os._exit(0)  # it did not exit: the test fails
    assert os.waitstatus_to_exitcode(os.waitpid(child, 0)[1]) == 1


# -- the bounds of a spec ---------------------------------------------------------------------


@pytest.mark.parametrize("change, fragment", [
    ({"repeats": 10 ** 8}, f"repeats: expected an integer in 1..{MAX_RUNS}"),
    ({"repeats": 600_000}, f"grid, repeats: expected at most {MAX_RUNS} runs, got 2 grid points"
                           " × 600000 repeats × 1 controllers = 1200000"),
    ({"grid": {"actuator": [1, 2, 3], "loss": [0.1 + i * 1e-5 for i in range(10_000)],
               "x0_offset": [i * 1e-5 for i in range(10_000)]}},
     "grid, repeats: expected at most 1000000 runs, got 300000000 grid points × 2 repeats"),
    ({"chunk": 2001}, "chunk, duration: expected at most 1000 s of runs a chunk (chunk ×"
                      " duration: its runs are in memory together), got 2001 × 0.5 s"),
])
def test_a_spec_beyond_the_bounds_is_one_line_before_any_work(change, fragment):
    data = tomllib.loads(SMALLEST)
    data.update(change)
    started = time.monotonic()
    with pytest.raises(InputError) as error:
        spec_from_dict(data, "my.toml")
    message = str(error.value)
    assert message.startswith("my.toml: ") and fragment in message and "\n" not in message
    assert time.monotonic() - started < 5


def test_a_family_asking_for_too_many_runs_is_refused(tmp_path):
    spec = tmp_path / "huge-family.toml"
    spec.write_text('extends = "generalisation"\nrepeats = 600000\n')
    with pytest.raises(InputError) as error:
        load_spec(spec)
    assert str(error.value) == (f"{spec}: repeats: expected at most {MAX_RUNS} runs, got 600000"
                                " repeats × 2 controllers = 1200000")


def test_the_packaged_specs_are_well_inside_the_bounds():
    for name in PACKAGED_CAMPAIGNS:
        spec = load_spec(name)
        assert spec.runs * 50 <= MAX_RUNS
        assert spec.chunk * spec.base.duration * 3 <= CHUNK_RUN_SECONDS


def test_a_spec_made_in_code_is_bounded_too(smallest, tmp_path):
    """calibrate makes its spec from a number of hours, past spec_from_dict's check."""
    spec = replace(load_spec(smallest[0]), repeats=MAX_RUNS)
    with pytest.raises(InputError, match=f"smallest: {2 * MAX_RUNS} runs: expected at most"):
        run_campaign(spec, tmp_path / "run", workers=1, progress=False)
    assert not (tmp_path / "run").exists()
