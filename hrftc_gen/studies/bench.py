"""``hrftc-gen bench``: what each step costs, side by side, measured in one run.

- The generated C (``bench_main.c``, built at -O2 and at -O3 -march=native): every step replays
  the same recorded closed loop; min and median over trials of the time per call.
- Callgrind instructions per call of the -O2 build where valgrind is installed (the figure that
  does not depend on the machine's load).
- The same Functions through CasADi's virtual machine from Python, one call at a time and in
  batch through ``Function.map`` (no Python between samples).
- What a user would otherwise run on the same model, on the joint state (the JUKF's model),
  compared with the C JUKF step: filterpy's UnscentedKalmanFilter (the ``bench`` extra) with
  the arm written by hand in numpy (:class:`HandWrittenA465`, what a filterpy user has), and
  again with the plant emitted from the CasADi model by :mod:`hrftc_gen.emit.sx_emit` (the fastest
  Python model there is: it isolates filterpy's own cost); a vectorised numpy UKF with the
  emitted plant over all sigma points at once.
- The batch engine: AJUKF filter steps per second over many open-loop runs on all cores.
- Data-independent timing: each struct API step's median and worst time over the fuzz
  driver's closed-loop inputs (:func:`step_time_spread`).
- Footprint: sizeof of the structs, the deepest stack of each entry point (gcc
  ``-fcallgraph-info=su``), and the library's undefined symbols (no allocator among them: zero
  heap use).
- A 10 s closed loop (paper-table2, HRFTC + AJUKF) with each backend, wall time.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shutil
import subprocess
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import casadi as ca
import numpy as np

from ..run.backends import SymbolicBackend, rendered_folder
from ..run.batch import BatchEngine
from ..emit.build import find_compiler, library_sources
from ..symbolic.config import GeneratorConfig
from ..errors import BuildError
from ..symbolic.estimation import filter_step, filter_trajectory
from ..symbolic.model import A465, N_JOINTS, N_STATES, runge_kutta_step
from ..emit.sx_emit import numpy_function
from ..emit.registry import registry
from ..run.scenario import load_scenario
from ..run.sim import (controller_step, feedforward_torque, initial_filter_state,
                  simulate_closed_loop, start_controller)
from ..emit.verify import reference_trajectory

C_BUILDS = {"c -O2": ("-O2",), "c -O3 -march=native": ("-O3", "-march=native")}
#: Calls per step callgrind counts (the average over the driver's run along the trajectory).
INSTRUCTION_CALLS = 1000
FILTERPY_INSTALLED = importlib.util.find_spec("filterpy") is not None
ALLOCATORS = ("malloc", "calloc", "realloc", "free", "aligned_alloc", "posix_memalign",
              "valloc", "memalign", "reallocarray")


def _timed(function, repeats: int, trials: int) -> tuple[float, float]:
    """(min, median) over ``trials`` of the mean time in µs of ``repeats`` calls."""
    times = []
    for _ in range(trials):
        start = time.perf_counter()
        for _ in range(repeats):
            function()
        times.append((time.perf_counter() - start) / repeats * 1e6)
    return float(np.min(times)), float(np.median(times))


def _entry(name: str, impl: str, us: tuple[float, float], instructions: float | None = None):
    return {"name": name, "impl": impl, "us_min": round(us[0], 4), "us_median": round(us[1], 4),
            "instructions": None if instructions is None else round(instructions)}


def _run_compiler(command: list[str]) -> None:
    result = subprocess.run(command, capture_output=True, text=True, check=False)
    if result.returncode != 0:
        raise BuildError(f"compiling the benchmark failed: {result.stderr.strip()[:300]}")


def build_benchmark(folder: Path, build: Path, flags: tuple[str, ...], target: str,
                    callgraph: bool = False) -> Path:
    """``build/target/bench``: bench_main.c linked with the library compiled under ``flags``,
    its objects beside it (with gcc's call graph and stack use, ``.ci``, when ``callgraph``)."""
    out = build / target
    out.mkdir(parents=True, exist_ok=True)
    compiler = find_compiler()
    common = [compiler, "-std=c99", *flags, "-Wall", "-Wextra"]
    objects = []
    for source in library_sources(folder, batch=False):
        obj = out / (source.stem + ".o")
        _run_compiler(common + (["-fcallgraph-info=su"] if callgraph else [])
                      + ["-c", str(source), "-o", str(obj)])
        objects.append(str(obj))
    program = out / "bench"
    _run_compiler(common + [str(folder / "bench_main.c"), *objects, "-lm", "-o", str(program)])
    return program


def c_timings(folder: Path, build: Path, calls: int, trials: int,
              builds: tuple[str, ...] = tuple(C_BUILDS)) -> tuple[list[dict], Path]:
    """Per-call times of each C build in ``builds`` (the first is -O2, whose program the
    instruction counts and the footprint use)."""
    entries, o2 = [], None
    for impl, flags in ((impl, C_BUILDS[impl]) for impl in builds):
        # The -O2 build's objects carry the call graph the footprint reads.
        program = build_benchmark(folder, build, flags, flags[0].lstrip("-"), callgraph=o2 is None)
        o2 = o2 or program
        lines = subprocess.run([str(program), str(calls), str(trials)], capture_output=True,
                               text=True, check=True).stdout.splitlines()
        for line in lines:
            row = json.loads(line)
            entries.append(_entry(row["name"], impl, (row["ns_min"] / 1e3, row["ns_median"] / 1e3)))
    return entries, o2


def step_time_spread(folder: Path, build: Path, calls: int, seed: int = 1) -> list[dict]:
    """Each struct API step's time over the fuzz driver's closed-loop inputs (good samples,
    dropouts, a full dropout, subnormal covariances, bad measurements and references,
    corrupted states), built at -O2 without sanitizers: per call the least of a few repeats
    from the same state (so what varies is what the data does, not the machine), then the
    median and the worst over the calls."""
    out = build / "fuzz-timing"
    out.mkdir(parents=True, exist_ok=True)
    program = out / "hrftc_fuzz"
    sources = [str(folder / "fuzz_main.c")] + [str(s) for s in library_sources(folder, batch=False)]
    _run_compiler([find_compiler(), "-std=c99", "-O2", "-Wall", "-Wextra", *sources, "-lm",
                   "-o", str(program)])
    lines = subprocess.run([str(program), "--time", str(seed), str(calls)], capture_output=True,
                           text=True, check=True).stdout.splitlines()
    return [json.loads(line) for line in lines]


def _counted_copies() -> dict[str, str]:
    """The environment callgrind counts in. glibc copies blocks of 4 KB and more (a 6-joint arm's
    17.5 KB controller state; the A465's 3.4 KB is below) with one ``rep movsb``, which the CPU
    retires as one instruction and callgrind counts once per byte: 17,544 "instructions" a
    copy, three copies a step. Raising glibc's threshold for it counts the copy as the vector
    loop glibc uses below it (about 1,700 instructions), what the copy is on other machines."""
    tunables = [os.environ.get("GLIBC_TUNABLES", ""),
                "glibc.cpu.x86_rep_movsb_threshold=1000000000"]
    return {**os.environ, "GLIBC_TUNABLES": ":".join(filter(None, tunables))}


def callgrind_instructions(program: Path, names: list[str], calls: int) -> dict[str, float]:
    """Instructions per call of each step under callgrind (the driver's run_<name> loop)."""
    if shutil.which("valgrind") is None:
        return {}
    counts = {}
    with tempfile.TemporaryDirectory(prefix="hrftc-callgrind-") as scratch:
        for name in names:
            out = Path(scratch) / f"{name}.out"
            subprocess.run(["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}",
                            f"--toggle-collect=run_{name}", str(program), "--count", name,
                            str(calls)], capture_output=True, check=True, env=_counted_copies())
            totals = re.search(r"^(?:summary|totals):\s+(\d+)", out.read_text(), re.MULTILINE)
            counts[name] = int(totals.group(1)) / calls
    return counts


def footprint(program: Path) -> dict:
    """sizeof of the structs, deepest stack per entry point, undefined symbols of the library,
    from a benchmark built with ``callgraph`` (:func:`build_benchmark`)."""
    sizes = json.loads(subprocess.run([str(program), "--sizes"], capture_output=True, text=True,
                                      check=True).stdout)
    frames, calls, undefined, defined = {}, {}, set(), set()
    for obj in sorted(program.parent.glob("*.o")):
        graph = obj.with_suffix(".ci").read_text()
        for title, size in re.findall(r'node: \{ title: "([^"]+)" label: "[^"]*?(\d+) bytes', graph):
            frames[title] = int(size)
        for src, dst in re.findall(r'edge: \{ sourcename: "([^"]+)" targetname: "([^"]+)"', graph):
            calls.setdefault(src, set()).add(dst)
        symbols = subprocess.run(["nm", "-u", str(obj)], capture_output=True, text=True,
                                 check=True).stdout.split()
        undefined.update(s for s in symbols if s != "U")
        table = subprocess.run(["nm", "--defined-only", str(obj)], capture_output=True,
                               text=True, check=True).stdout.split("\n")
        defined.update(line.split()[-1] for line in table if line.strip())
    undefined -= defined  # what the library needs from outside: libm and libc only

    def deepest(name: str, seen: frozenset = frozenset()) -> int:
        below = [deepest(c, seen | {name}) for c in calls.get(name, ()) if c not in seen]
        return frames.get(name, 0) + max(below, default=0)

    public = sorted(n for n in frames if n.startswith("hrftc_") and "_casadi" not in n
                    and n[len("hrftc_"):] not in ("check_range", "check_diagonal", "check_choices"))
    heap = sorted(s for s in undefined if s.lstrip("_") in ALLOCATORS)
    return {"sizeof": sizes["sizeof"], "real_bytes": sizes["real_bytes"],
            "max_stack_bytes": {n: deepest(n) for n in public},
            "undefined_symbols": sorted(undefined), "heap_functions_called": heap,
            "zero_heap": not heap}


def casadi_timings(config: GeneratorConfig, names: list[str], samples: int, trials: int
                   ) -> list[dict]:
    """Each Function through CasADi's VM from Python, call by call and through Function.map."""
    arm = config.plant()
    run = reference_trajectory(arm, samples * arm.Te)
    functions = {e.name: e.function for e in registry(config)}
    entries = []
    for name in names:
        f = functions[name]
        if name == "plant_step":
            args = [run["x"][:samples], run["tau"][:samples], run["rho"][:samples]]
        else:
            step = filter_step(arm, name.removesuffix("_step"), config.filter)
            inputs = filter_trajectory(step, run["tau"], run["y"])
            args = [inputs[n][:samples] for n in f.name_in()]
        columns = [np.asarray(a, dtype=float).T for a in args]
        one = [ca.DM(c[:, 0]) for c in columns]
        shaped = [ca.reshape(v, *f.size_in(i)) for i, v in enumerate(one)]
        entries.append(_entry(name, "casadi vm, per call", _timed(lambda: f.call(shaped), 20, trials)))
        mapped = f.map(samples)
        stacked = [np.hstack([c[:, j].reshape(f.size_in(i), order="F") for j in range(samples)])
                   for i, c in enumerate(columns)]
        us = _timed(lambda: mapped(*stacked), 1, trials)
        entries.append(_entry(name, "casadi vm, Function.map", (us[0] / samples, us[1] / samples)))
    return entries


class HandWrittenA465:
    """The arm as a filterpy user without hrftc_gen writes it for ``fx``, one sigma point per
    call: eq. (43)'s D(θ), C(θ, ω) and g(θ) as numpy arrays, three functions as
    :mod:`hrftc_gen.symbolic.model` spells them, ω̇ by ``np.linalg.solve``, stepped by the
    filter's Runge-Kutta scheme. Written out again on purpose rather than derived from the CasADi
    model, since it stands for the code a user would have instead; a test holds it to the
    CasADi plant within 1e-12."""

    def __init__(self, arm: A465, integrator: str):
        self.p, self.integrator = arm.parameters, integrator
        self.substeps, self.h = arm.discretisation.substeps, arm.Te / arm.discretisation.substeps

    def mass_matrix(self, theta):
        p = self.p
        s2, s3, c2, c3 = np.sin(theta[1]), np.sin(theta[2]), np.cos(theta[1]), np.cos(theta[2])
        c23 = np.cos(theta[1] - theta[2])
        d11 = (p.b1 + p.b5 + p.b2 * s2**2 + p.b6 * c2**2 + p.b4 * s3**2 + p.b7 * c3**2
               + 2 * p.b3 * s2 * s3)
        return np.array([[d11, 0.0, 0.0],
                         [0.0, p.b13 + 0.5 * p.b3 * c23, p.b14 + 0.5 * p.b3 * c23],
                         [0.0, p.b17 + 0.5 * p.b3 * c23, p.b16]])

    def coriolis_matrix(self, theta, omega):
        p = self.p
        s2, s3, c2, c3 = np.sin(theta[1]), np.sin(theta[2]), np.cos(theta[1]), np.cos(theta[2])
        s23, S23 = np.sin(theta[1] - theta[2]), np.sin(theta[1] + theta[2])
        w1, w2, w3 = omega
        return np.array([
            [0.0, (p.b2 * s2 * c2 + p.b3 * c2 * s3) * w1, (p.b3 * s2 * c3 + p.b4 * s3 * c3) * w1],
            [-(2 * p.b11 * s2 * c2 + 2 * p.b12 * s3 * c3 + 0.5 * p.b3 * S23) * w1,
             -0.5 * p.b3 * s23 * w2 + p.b10, 0.5 * p.b3 * s23 * w3],
            [-(2 * p.b12 * s3 * c3 + 0.5 * p.b3 * s2 * c3) * w1, -0.5 * p.b3 * s23 * w2, p.b15]])

    def gravity(self, theta):
        p = self.p
        return np.array([0.0, p.b8 * np.sin(theta[1]) + p.b9 * np.sin(theta[2]),
                         p.b9 * np.sin(theta[2])])

    def dynamics(self, x, tau, rho):
        theta, omega = x[:N_JOINTS], x[N_JOINTS:]
        rhs = (1 - rho) * tau - self.coriolis_matrix(theta, omega) @ omega - self.gravity(theta)
        return np.concatenate([omega, np.linalg.solve(self.mass_matrix(theta), rhs)])

    def plant_step(self, x, tau, rho):
        for _ in range(self.substeps):
            x = runge_kutta_step(lambda z: self.dynamics(z, tau, rho), x, self.h, self.integrator,
                                 np.zeros(N_STATES))
        return x


class NumpyJointUKF:
    """The textbook UKF on the JUKF's joint state [x; ρ] (random-walk ρ, y = [θ; ω] + v, the
    paper's α, β, κ), sigma points propagated all at once through the filter's model of the
    plant (its integrator), spelled in numpy."""

    def __init__(self, config: GeneratorConfig):
        arm = config.plant()
        step = filter_step(arm, "jukf", config.filter)
        self.options, self.n = step.options, step.n
        x, tau, rho = (ca.SX.sym(name, size) for name, size in
                       (("x", N_STATES), ("tau", N_JOINTS), ("rho", N_JOINTS)))
        model = arm.plant_step_expr(x, tau, rho, self.options.integrator)
        self.plant = numpy_function(ca.Function("plant", [x, tau, rho], [ca.cse(model)]))
        w0m, w0c, wi = step.weights
        self.Wm = np.full(2 * self.n + 1, wi)
        self.Wc = self.Wm.copy()
        self.Wm[0], self.Wc[0] = w0m, w0c
        self.spread = step.spread

    def transition(self, X: np.ndarray, tau: np.ndarray) -> np.ndarray:
        x, rho = X[:N_STATES], X[N_STATES:]
        taus = np.broadcast_to(tau[:, None], (N_JOINTS, X.shape[1]))
        return np.vstack([np.array(self.plant(x, taus, rho)[0]), rho])

    def step(self, x, P, Q, R, tau, y):
        L = np.linalg.cholesky(P)
        sigma = np.hstack([x[:, None], x[:, None] + self.spread * L, x[:, None] - self.spread * L])
        gamma = self.transition(sigma, tau)
        x_pred = gamma @ self.Wm
        d = gamma - x_pred[:, None]
        P_pred = (self.Wc * d) @ d.T + Q
        Pyy = P_pred[:N_STATES, :N_STATES] + R
        Pxy = P_pred[:, :N_STATES]
        K = np.linalg.solve(Pyy, Pxy.T).T
        return x_pred + K @ (y - x_pred[:N_STATES]), P_pred - K @ Pyy @ K.T


def comparator_timings(config: GeneratorConfig, steps: int, trials: int) -> list[dict]:
    """filterpy's UKF (if installed), on each plant model, and the vectorised numpy UKF on the
    JUKF's model."""
    arm = config.plant()
    run = reference_trajectory(arm, (steps + 1) * arm.Te)
    ukf = NumpyJointUKF(config)
    n = ukf.n
    x0, P0 = np.concatenate([run["y"][0], np.zeros(N_JOINTS)]), 10.0 * np.eye(n)
    Q, R = 1e-10 * np.eye(n), 1e-2 * np.eye(N_STATES)

    def numpy_run():
        x, P = x0, P0
        for k in range(1, steps + 1):
            x, P = ukf.step(x, P, Q, R, run["tau"][k - 1], run["y"][k])

    entries = [_entry("jukf_step", "numpy, vectorised", tuple(v / steps for v in
                                                             _timed(numpy_run, 1, trials)))]
    if not FILTERPY_INSTALLED:
        return entries
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
    o = ukf.options
    points = MerweScaledSigmaPoints(n, alpha=o.alpha, beta=o.beta, kappa=o.kappa)
    models = {"filterpy, hand-written model": HandWrittenA465(arm, o.integrator).plant_step,
              "filterpy, emitted model": lambda x, tau, rho: ukf.plant(x, tau, rho)[0]}
    for impl, plant in models.items():
        def fx(x, dt, tau, plant=plant):
            return np.concatenate([plant(x[:N_STATES], tau, x[N_STATES:]), x[N_STATES:]])

        def filterpy_run(fx=fx):
            f = UnscentedKalmanFilter(dim_x=n, dim_z=N_STATES, dt=arm.Te,
                                      hx=lambda x: x[:N_STATES], fx=fx, points=points)
            f.x, f.P, f.Q, f.R = x0.copy(), P0.copy(), Q, R
            for k in range(1, steps + 1):
                f.predict(tau=run["tau"][k - 1])
                f.update(run["y"][k])

        entries.append(_entry("jukf_step", impl, tuple(v / steps for v in
                                                      _timed(filterpy_run, 1, trials))))
    return entries


def batch_throughput(config: GeneratorConfig, runs: int, duration: float) -> dict:
    """AJUKF filter steps per second of the batch engine over ``runs`` open-loop runs (no logs
    kept beyond the engine's own), on all cores; then closed-loop steps over the same runs."""
    batch = BatchEngine(config)
    base = load_scenario("paper-table2")
    # Fault-free, the filter started at the arm's state, alarms from 1 s.
    scenario = replace(base, duration=duration, faults=(), filter=replace(base.filter, x0=base.x0),
                       detector=replace(base.detector, warmup=1.0))
    step = filter_step(config.plant(), "ajukf", config.filter)
    samples = int(round(duration / config.discretisation.Te))
    state = np.tile(np.concatenate(initial_filter_state(scenario, step.n, step.n_stats)),
                    (runs, 1))
    rng = np.random.default_rng(0)
    t = np.arange(samples) * config.discretisation.Te
    tau = feedforward_torque(config.plant(), scenario.reference, t)
    w = np.sqrt(1e-5) * rng.standard_normal((runs, samples, N_STATES))
    v = np.sqrt(1e-5) * rng.standard_normal((runs, samples, N_STATES))
    rho = np.zeros((runs, samples, N_JOINTS))
    x0 = np.tile(np.asarray(scenario.x0, dtype=float), (runs, 1))
    start = time.perf_counter()
    result = batch.run(step.name, state, x0, tau, rho, w, v, logs=False, lanes=True)
    seconds = time.perf_counter() - start
    # The same runs in closed loop (HRFTC, AJUKF) tracking the reference.
    loop = controller_step(config, "ajukf")
    controller = start_controller(batch.backend, loop, scenario, "hrftc", 0.04)
    start = time.perf_counter()
    closed = batch.run(loop.name, np.tile(controller, (runs, 1)), x0,
                       np.hstack(scenario.reference.evaluate(t)), rho, w, v, logs=False,
                       lanes=True)
    closed_seconds = time.perf_counter() - start
    return {"runs": runs, "samples": samples, "threads": batch.threads,
            "seconds": round(seconds, 4), "filter_steps_per_second": round(runs * samples / seconds),
            "closed_loop_steps_per_second": round(runs * samples / closed_seconds),
            "failed_runs": int(np.count_nonzero(result.status) + np.count_nonzero(closed.status))}


def closed_loop_timings(config: GeneratorConfig, duration: float) -> tuple[list[dict], dict]:
    """paper-table2 closed loop (HRFTC, AJUKF) with each backend: wall time and agreement."""
    scenario = replace(load_scenario("paper-table2"), duration=duration)
    engines = {"c (batch engine loop)": BatchEngine(config),
               "c (per-sample calls from Python)": None, "symbolic": SymbolicBackend(config)}
    engines["c (per-sample calls from Python)"] = engines["c (batch engine loop)"].backend
    controller_step(config, "ajukf").offsets()  # the H∞ design: no backend's cost
    entries, trajectories = [], {}
    for impl, engine in engines.items():
        times = []
        for _ in range(1 if impl == "symbolic" else 3):  # the symbolic run is long enough
            start = time.perf_counter()
            truth, _, _ = simulate_closed_loop(engine, config, scenario, "hrftc", "ajukf", 0.04)
            times.append((time.perf_counter() - start) * 1e6)
        trajectories[impl] = truth.x
        entries.append(_entry(f"closed loop {duration:g} s", impl,
                              (float(np.min(times)), float(np.median(times)))))
    reference = trajectories["symbolic"]
    agreement = {impl: float(np.max(np.abs(x - reference))) for impl, x in trajectories.items()
                 if impl != "symbolic"}
    return entries, {"max_abs_state_difference_vs_symbolic": agreement}


#: What `bench --robot` leaves out: the rows that are the A465's alone.
NOT_FOR_A_ROBOT = [
    "the hand-written and filterpy comparators, the closed loop through `simulate` and the batch"
    " engine's throughput: the A465's (eq. 43) only; other arms run from `generate --robot`",
    "the step time over the fuzz driver's inputs: a second build of the controller's source"
    " (minutes for six joints); `make fuzz` in a generated folder runs the driver",
    "the -O3 -march=native build: an arm from a URDF builds -O2 only",
]


def not_measured(quick: bool = False, robot: bool = False) -> list[str]:
    """What this run does not measure, and how to make it: said, not silently left out."""
    if robot:
        missing = list(NOT_FOR_A_ROBOT)
    else:
        missing = ["the -O3 -march=native build: --quick builds -O2 only"] if quick else []
        if not FILTERPY_INSTALLED:
            missing.append("the filterpy rows and ratios: filterpy is not installed"
                           " (pip install '.[bench]')")
    if shutil.which("valgrind") is None:
        missing.append("instructions per step: valgrind is not installed"
                       " (apt-get install valgrind)")
    return missing


#: The steps timed and counted one by one (the struct API's steps are counted too).
STEP_NAMES = ["plant_step", "ukf_step", "aukf_step", "jukf_step", "ajukf_step"]


def c_rows(folder: Path, build: Path, calls: int, trials: int,
           builds: tuple[str, ...]) -> tuple[list[dict], Path]:
    """:func:`c_timings` of ``builds``, the -O2 rows with their instructions per call (the
    same calls quick or not: a count is the code's, not a timing to hurry), and the -O2
    program (for the footprint)."""
    entries, program = c_timings(folder, build, calls, trials, builds)
    instructions = callgrind_instructions(program, STEP_NAMES + ["hrftc_step", "hrftc_step_jukf"],
                                          INSTRUCTION_CALLS)
    for entry in entries:
        if entry["impl"] == "c -O2":
            entry["instructions"] = (round(instructions[entry["name"]])
                                     if entry["name"] in instructions else None)
    return entries, program


def least_us(entries: list[dict], name: str, impl: str) -> float:
    """The least µs per call of ``name`` by ``impl`` among ``entries``."""
    return next(e["us_min"] for e in entries if e["name"] == name and e["impl"] == impl)


def robot_bench(config: GeneratorConfig, quick: bool = False) -> dict:
    """`bench --robot`: the generated C of another arm: per-call times at -O2, instructions per
    step, the footprint, and CasADi's VM beside them (:data:`NOT_FOR_A_ROBOT` says what is
    left out)."""
    calls, trials = (200, 3) if quick else (1000, 11)
    folder = rendered_folder(config)
    with tempfile.TemporaryDirectory(prefix="hrftc-bench-") as scratch:
        entries, program = c_rows(folder, Path(scratch), calls, trials, ("c -O2",))
        memory = footprint(program)
    entries += casadi_timings(config, STEP_NAMES, 20 if quick else 100, 3 if quick else 5)
    ratios = {f"{name}: casadi vm per call / c": least_us(entries, name, "casadi vm, per call")
              / least_us(entries, name, "c -O2") for name in STEP_NAMES}
    arm = config.plant()
    return {"robot": {"name": arm.name, "joints": list(arm.joints), "n": arm.n},
            "entries": entries, "ratios": {k: round(v, 2) for k, v in ratios.items()},
            "footprint": memory, "quick": quick, "not_measured": not_measured(quick, robot=True)}


def bench(config: GeneratorConfig | None = None, quick: bool = False) -> dict:
    config = config or GeneratorConfig()
    if config.robot is not None:
        return robot_bench(config, quick)
    calls, trials = (500, 5) if quick else (2000, 21)
    folder = rendered_folder(config)
    with tempfile.TemporaryDirectory(prefix="hrftc-bench-") as scratch:
        build = Path(scratch)
        # --quick builds the library once less: a build is most of a quick run
        entries, program = c_rows(folder, build, calls, trials,
                                  ("c -O2",) if quick else tuple(C_BUILDS))
        memory = footprint(program)
        spread = step_time_spread(folder, build, 1000 if quick else 5000)
    entries += casadi_timings(config, STEP_NAMES, 50 if quick else 200, 3 if quick else 7)
    comparators = comparator_timings(config, 20 if quick else 100, 2 if quick else 3)
    entries += comparators
    loop_entries, agreement = closed_loop_timings(config, 2.0 if quick else 10.0)
    entries += loop_entries
    throughput = batch_throughput(config, 32 if quick else 64, 0.25 if quick else 2.0)

    def us(name, impl):
        return least_us(entries, name, impl)

    ratios = {}
    for name in STEP_NAMES:
        ratios[f"{name}: casadi vm per call / c"] = us(name, "casadi vm, per call") / us(name, "c -O2")
        ratios[f"{name}: Function.map / c"] = us(name, "casadi vm, Function.map") / us(name, "c -O2")
    for e in comparators:  # those that ran (filterpy's only where it is installed)
        ratios[f"{e['name']}: {e['impl']} / c"] = e["us_min"] / us(e["name"], "c -O2")
    loop = f"closed loop {2.0 if quick else 10.0:g} s"
    ratios[f"{loop}: symbolic / c"] = us(loop, "symbolic") / us(loop, "c (batch engine loop)")
    ratios[f"{loop}: symbolic / c per-sample"] = (us(loop, "symbolic")
                                                  / us(loop, "c (per-sample calls from Python)"))
    for row in spread:
        ratios[f"{row['name']}: worst / median over fuzz inputs"] = (row["worst_ns"]
                                                                     / row["median_ns"])
    return {"entries": entries, "ratios": {k: round(v, 2) for k, v in ratios.items()},
            "footprint": memory, "batch": throughput, "closed_loop": agreement,
            "step_time_over_fuzz_inputs": spread, "quick": quick,
            "not_measured": not_measured(quick)}


def format_bench(report: dict) -> str:
    lines = [f"not measured: {what}" for what in report["not_measured"]]
    lines += [f"{'step':<20} {'implementation':<34} {'min µs':>10} {'median µs':>10} {'instr':>8}"]
    for e in report["entries"]:
        instructions = "" if e["instructions"] is None else str(e["instructions"])
        lines.append(f"{e['name']:<20} {e['impl']:<34} {e['us_min']:>10.3f} {e['us_median']:>10.3f}"
                     f" {instructions:>8}")
    lines.append("")
    lines += [f"{name:<52} {value:>10.1f}" for name, value in report["ratios"].items()]
    if "robot" in report:
        r = report["robot"]
        lines.insert(0, f"arm {r['name']}: {r['n']} joints ({', '.join(r['joints'])})")
    else:
        lines += _host_rows(report)
    f = report["footprint"]
    lines.append("sizeof: " + ", ".join(f"{k} {v} B" for k, v in f["sizeof"].items()))
    lines.append("max stack: " + ", ".join(f"{k} {v} B" for k, v in f["max_stack_bytes"].items()
                                           if k in ("hrftc_step", "hrftc_step_jukf",
                                                    "hrftc_ajukf_step", "hrftc_plant_step")))
    lines.append("heap: " + ("none (no allocator among the library's undefined symbols: "
                             + " ".join(f["undefined_symbols"]) + ")" if f["zero_heap"]
                             else "calls " + " ".join(f["heap_functions_called"])))
    if "robot" not in report:
        lines += _spread_rows(report)
    return "\n".join(lines)


def _host_rows(report: dict) -> list[str]:
    b = report["batch"]
    return ["", f"batch engine: {b['filter_steps_per_second']:,} AJUKF filter steps/s, "
                f"{b['closed_loop_steps_per_second']:,} closed-loop HRFTC steps/s "
                f"({b['runs']} runs x {b['samples']} samples on {b['threads']} threads, lanes)"]


def _spread_rows(report: dict) -> list[str]:
    lines = []
    for row in report["step_time_over_fuzz_inputs"]:
        lines.append(f"{row['name']} over the fuzz driver's {row['calls']} closed-loop inputs: "
                     f"median {row['median_ns'] / 1e3:.2f} µs, worst {row['worst_ns'] / 1e3:.2f}"
                     f" µs ({row['worst_kind']}), worst/median "
                     f"{row['worst_ns'] / row['median_ns']:.2f}")
    agreement = report["closed_loop"]["max_abs_state_difference_vs_symbolic"]
    lines.append("closed loop, max |x - x_symbolic|: "
                 + ", ".join(f"{k} {v:.2e}" for k, v in agreement.items()))
    return lines
