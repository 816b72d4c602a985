"""The example program builds with the generated Makefile and CMakeLists.txt, and runs."""

import re
import subprocess



def _run_example(binary):
    result = subprocess.run([str(binary)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr
    state = re.search(r"x\(2 s\) =((?: [+-]\d+\.\d+){6})", result.stdout)
    assert state, result.stdout
    x = [float(v) for v in state.group(1).split()]
    assert all(abs(v) < 0.2 for v in x[:3]), x  # the PD law brought the arm near zero
    assert "plant_step with a NaN angle: an input holds NaN or Inf" in result.stdout


def test_makefile_builds_library_and_example(generated_copy, require_tool):
    make = require_tool("make")
    result = subprocess.run([make, "CFLAGS=-std=c99 -O2 -Wall -Wextra -Werror"], cwd=generated_copy,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "warning" not in result.stderr
    assert (generated_copy / "libhrftc.a").is_file()
    _run_example(generated_copy / "hrftc_example")


def test_cmake_builds_library_and_example(generated_copy, tmp_path, require_tool):
    cmake = require_tool("cmake")
    build = tmp_path / "build"
    for command in ([cmake, "-S", str(generated_copy), "-B", str(build),
                     "-DCMAKE_C_FLAGS=-Wall -Wextra -Werror"],
                    [cmake, "--build", str(build)]):
        result = subprocess.run(command, capture_output=True, text=True, timeout=300)
        assert result.returncode == 0, result.stdout + result.stderr
    _run_example(build / "hrftc_example")
