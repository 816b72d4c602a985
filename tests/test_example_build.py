"""The example program builds with the generated Makefile and CMakeLists.txt, and runs: the
controller (hrftc_init, hrftc_step) in closed loop with the plant under paper-table2's faults."""

import re
import subprocess

from hrftc_gen.run.scenario import load_scenario

ALARM = re.compile(r"^\s*(\d+\.\d+) s  alarm on actuator (\d), loss estimate (\d+\.\d+)"
                   r" \((.*)\)$", re.MULTILINE)


def _run_example(binary):
    result = subprocess.run([str(binary)], capture_output=True, text=True, timeout=120)
    out = result.stdout
    assert result.returncode == 0, out + result.stderr
    alarms = [(float(t), int(a), float(rho), why) for t, a, rho, why in ALARM.findall(out)]
    assert not [a for a in alarms if "false alarm" in a[3]], out
    faults = load_scenario("paper-table2").faults
    assert len(faults) == 3
    for fault in faults:  # each of Table 2's faults is detected after it, within 0.1 s
        own = [a for a in alarms if a[1] == fault.actuator]
        assert own, f"no alarm on actuator {fault.actuator}:\n{out}"
        time, _, estimate, why = own[0]
        assert why == f"fault {fault.loss:.1f} at {fault.time:.1f} s", out  # the example's faults
        assert fault.time <= time <= fault.time + 0.1, out
        assert 0 < estimate < 1, out
    # The switch leaves the H-infinity law at the first detection, not before.
    switch = re.search(r"^\s*(\d+\.\d+) s  law: (NTSM-FTC|blend)", out, re.MULTILINE)
    assert switch and float(switch.group(1)) >= min(f.time for f in faults), out
    rms = re.search(r"tracking error after the warm-up: RMS (\d+\.\d+) rad", out)
    assert rms and float(rms.group(1)) < 0.1, out
    losses = re.search(r"estimated losses \(mean of the last second\):((?: \d\.\d+ \(true"
                       r" \d\.\d\)){3})", out)
    assert losses, out
    estimates = [float(v) for v in re.findall(r" (\d\.\d+) \(true", losses.group(1))]
    for fault in faults:
        assert abs(estimates[fault.actuator - 1] - fault.loss) < 0.02, out
    assert ("hrftc_step with an infinite angle: an input holds NaN or Inf; state unchanged"
            in out)
    assert "hrftc_step with a NaN angle: ok, channel 2 not delivered (a dropout)" in out
    assert "hrftc_plant_step with a NaN angle: an input holds NaN or Inf" in out


def test_makefile_builds_library_and_example(generated_copy, require_tool):
    make = require_tool("make")
    # The rules are what is tested here: -O0 keeps the compile short (the strict -O2 build of the
    # same sources is test_codegen's), and the example's numbers are the same on this host.
    result = subprocess.run([make, "-j2", "CFLAGS=-std=c99 -pedantic -O0 -Wall -Wextra -Werror"],
                            cwd=generated_copy, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "warning" not in result.stderr
    assert (generated_copy / "libhrftc.a").is_file()
    _run_example(generated_copy / "hrftc_example")


def test_cmake_builds_library_and_example(generated_copy, tmp_path, require_tool):
    cmake = require_tool("cmake")
    build = tmp_path / "build"
    for command in ([cmake, "-S", str(generated_copy), "-B", str(build),
                     "-DCMAKE_C_FLAGS=-pedantic -Wall -Wextra -Werror"],
                    [cmake, "--build", str(build)]):
        result = subprocess.run(command, capture_output=True, text=True, timeout=300)
        assert result.returncode == 0, result.stdout + result.stderr
    _run_example(build / "hrftc_example")
