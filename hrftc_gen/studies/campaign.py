"""Monte-Carlo campaigns: thousands of closed-loop runs over fault size, fault time and noise,
one row per run (`hrftc-gen campaign --spec FILE`).

A spec (TOML; ``robustness-small``, ``paper-noise`` and the ``generalisation`` family are
packaged) names the base scenario, the axes of the study and what to run::

    name = "robustness-small"
    description = "..."
    base = "paper-table2"      # scenario (packaged or a file): reference, x0, filter start; its
                               # faults and noise are replaced by the draws below
    duration = 6.0             # s per run (default: the base's)
    warmup = 2.0               # s before the detector may alarm (default: the base's)
    controllers = ["hrftc", "hinf"]   # every draw runs under each: paired comparisons
    estimator = "ajukf"
    threshold = 0.04           # detector threshold (default: the packaged calibration)
    repeats = 20               # draws per grid point, each with its own noise and random values
    seed = 1                   # of the draws: a run's values and noise follow from (seed, draw)
    chunk = 32                 # runs per chunk: the unit of work, of writing and of resuming
    metrics = ["detection", "estimation", "false_alarm", "tracking", "torque"]
    [grid]                     # every combination of these values
    actuator = [1, 2, 3]
    loss = [0.0, 0.3, 0.6, 0.9]    # 0: no fault (the run measures false alarms)
    [random]                   # per draw, uniform in [low, high] (noise variances: log-uniform)
    fault_time = [3.0, 4.0]
    measurement = [1e-6, 1e-4]
    process = [1e-9, 1e-5]

The axes are :data:`AXES`; one not named keeps its default (:data:`AXIS_DEFAULTS`; the fault
time: halfway between the warm-up and the end). Runs are numbered draw by draw, each draw's
runs controller by controller, the draws grid point by grid point; so a run's values depend on
the spec alone, never on how the runs are scheduled. A chunk is one call of the batch engine's
vector loop per controller (:func:`run_chunk`); chunks run on a local process pool or on a Dask
cluster and each is written as its own file when done, its sha256 beside it (in ``sha256sum``'s
format), so an interrupted campaign resumes with the chunks it has not written. A chunk is reused
only when it holds the rows it should and its bytes are those it was written with; one that was
cut short, edited or grew is run again (and said so on stderr), never merged.

A spec asks for at most :data:`MAX_RUNS` runs, in chunks of at most :data:`CHUNK_RUN_SECONDS`
seconds of simulated time; a local worker dies with the campaign process, however that dies.
"""

from __future__ import annotations

import csv
import ctypes
import dataclasses
import hashlib
import io
import json
import math
import multiprocessing
import os
import signal
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.stats import chi2

from .. import __version__
from ..run.backends import compiled_library
from ..run.batch import BatchEngine
from ..symbolic.config import GeneratorConfig
from ..symbolic.control import LAWS
from ..errors import InputError
from .excitation import fault_excitation
from ..run.family import ScenarioFamily, family_from_table
from ..files import check_writable, write_file
from ..symbolic.model import N_JOINTS
from ..run.scenario import Detector, Fault, NoisePhase, Scenario, load_scenario
from ..run.sim import (CLOSED_LOOP_ESTIMATORS, ControllerLog, Estimates, Truth, actuator_outcomes,
                  alarms, batch_closed_loops, batch_estimations, control_summary,
                  torque_sample_to_sample)
from ..tomlfile import TableReader, load_packaged_or_file

PACKAGED_CAMPAIGNS = ("robustness-small", "paper-noise", "generalisation",
                      "generalisation-tuning", "generalisation-healthy",
                      "generalisation-healthy-tuning", "generalisation-glitches", "ftc-comparison")
AXES = ("actuator", "loss", "fault_time", "process", "measurement", "x0_offset")
#: Defaults of axes a spec does not name (fault_time: see :meth:`CampaignSpec.default`).
AXIS_DEFAULTS = {"actuator": 1, "loss": 0.0, "process": 1e-5, "measurement": 1e-5,
                 "x0_offset": 0.0}
LOG_UNIFORM = ("process", "measurement")  # variances spanning decades
#: The metric groups a spec may collect, and the columns each adds to a row.
METRICS = {
    "detection": ("detected", "detection_delay", "peak_residual_fault_50ms"),
    "estimation": ("estimated_loss", "estimation_error"),
    "false_alarm": ("false_alarm", "peak_residual_healthy"),
    "tracking": ("tracking_rms_before", "tracking_rms_after", "tracking_rms_second_after"),
    "torque": ("peak_torque", "peak_torque_after", "torque_sample_to_sample_before",
               "torque_sample_to_sample_after"),
    "recovery": ("recovery_time", "effort_second_after"),
}
#: What a spec without ``metrics`` collects: all but the recovery, whose bound (1.5 × the
#: faulted joint's usual error over the run) suits laws that recover; for a law that does not
#: (H∞ alone after a large loss) the usual error is the degraded one and it "recovers" at once.
DEFAULT_METRICS = tuple(name for name in METRICS if name != "recovery")
IDENTITY = ("run", "draw", "controller", "seed") + AXES
TOP_KEYS = ("name", "description", "extends", "base", "duration", "warmup", "controllers",
            "estimator", "threshold", "repeats", "seed", "chunk", "metrics", "grid", "random",
            "family")
#: What a campaign can run each draw under: the closed-loop laws, and the filter alone on the
#: arm driven by the reference's feed-forward torque (``simulate --controller feedforward``).
RUNNERS = LAWS + ("feedforward",)
#: The columns of a family campaign: a row per run and actuator (:func:`family_rows`).
FAMILY_COLUMNS = (
    "run", "draw", "controller", "seed", "actuator",
    "fault_time", "loss", "nearest_fault", "faults",
    "excitation_30ms", "excitation_50ms", "excitation_1s",
    "detected", "detection_delay", "estimated_loss", "estimation_error",
    "false_alarm", "false_alarms", "first_false_alarm", "healthy_time", "peak_residual_healthy",
    "process", "measurement", "process_max", "measurement_max", "noise_changes",
    "process_change", "measurement_change", "glitches",
    "finite", "status", "tracking_rms", "peak_torque", "torque_sample_to_sample")
#: The most runs a spec may ask for: 74 times the largest packaged spec (13,500 runs); about
#: 5 core-hours of robustness-small's 6 s runs; and a table of a few hundred MB, which the merge
#: and the report hold in memory (10^8 runs would be 20 core-days and tens of GB).
MAX_RUNS = 1_000_000
#: The most simulated seconds a chunk may hold (chunk x duration): its runs are in memory
#: together, measured at 0.75 MB a run-second (3.7 MB in a family, whose feed-forward runs keep
#: the filter's covariances), so a worker needs at most about 4 GB; 3 times the packaged
#: specs' largest chunk (32 runs of 10 s).
CHUNK_RUN_SECONDS = 1000.0
SPEC_FILE, TABLE_FILE, CHUNKS = "campaign.json", "runs.csv", "chunks"
DETECTION_WINDOW = 0.05  # s: "detected within 50 ms" (the detector's target)


@dataclass(frozen=True)
class CampaignSpec:
    name: str
    base: Scenario
    base_name: str
    controllers: tuple[str, ...]
    estimator: str
    threshold: float | None
    repeats: int
    seed: int
    chunk: int
    metrics: tuple[str, ...]
    grid: dict[str, tuple[float, ...]] = field(default_factory=dict)
    random: dict[str, tuple[float, float]] = field(default_factory=dict)
    description: str = ""
    family: ScenarioFamily | None = None  # draws whole scenarios instead of axes' values

    @property
    def grid_points(self) -> int:
        return math.prod(len(values) for values in self.grid.values())

    @property
    def runs(self) -> int:
        return self.grid_points * self.repeats * len(self.controllers)

    @property
    def chunks(self) -> int:
        return -(-self.runs // self.chunk)

    @property
    def rows_per_run(self) -> int:
        return self.base.joints if self.family is not None else 1  # a family's: one per actuator

    def rows_of_chunk(self, index: int) -> int:
        return len(self.runs_of_chunk(index)) * self.rows_per_run

    @property
    def columns(self) -> tuple[str, ...]:
        if self.family is not None:
            return FAMILY_COLUMNS
        return IDENTITY + ("finite",) + tuple(c for m in self.metrics for c in METRICS[m])

    def default(self, axis: str) -> float:
        if axis == "fault_time":
            return 0.5 * (self.base.detector.warmup + self.base.duration)
        return AXIS_DEFAULTS[axis]

    def as_dict(self) -> dict:
        """The resolved spec (defaults filled in): what a campaign folder records."""
        return {"name": self.name, "base": self.base_name, "duration": self.base.duration,
                "warmup": self.base.detector.warmup, "controllers": list(self.controllers),
                "estimator": self.estimator, "threshold": self.threshold,
                "repeats": self.repeats, "seed": self.seed, "chunk": self.chunk,
                "metrics": list(self.metrics),
                "grid": {k: list(v) for k, v in self.grid.items()},
                "random": {k: list(v) for k, v in self.random.items()},
                **({"family": dataclasses.asdict(self.family)} if self.family else {}),
                "runs": self.runs, "chunks": self.chunks}

    def values(self, draw: int) -> tuple[int, dict[str, float]]:
        """The noise seed and the axes' values of ``draw`` (0-based)."""
        point = np.unravel_index(draw // self.repeats, [len(v) for v in self.grid.values()])
        values = {axis: self.default(axis) for axis in AXES}
        values.update({axis: grid[i] for (axis, grid), i in zip(self.grid.items(), point)})
        rng = np.random.default_rng([self.seed, draw])
        noise_seed = int(rng.integers(2 ** 32))
        for axis in AXES:  # a fixed order: the draws do not depend on the file's
            if axis in self.random:
                low, high = self.random[axis]
                if axis in LOG_UNIFORM:
                    values[axis] = float(np.exp(rng.uniform(np.log(low), np.log(high))))
                else:
                    values[axis] = float(rng.uniform(low, high))
        values["actuator"] = int(round(values["actuator"]))
        return noise_seed, values

    def scenario(self, draw: int) -> tuple[Scenario, dict[str, float]]:
        """The run of ``draw`` (its noise seed is the scenario's) and the axes' values (none
        for a family: the scenario is the draw)."""
        if self.family is not None:
            rng = np.random.default_rng([self.seed, draw])
            seed = int(rng.integers(2 ** 32))
            return self.family.draw(self.base, rng, f"{self.name}#{draw}", seed), {}
        seed, values = self.values(draw)
        base = self.base
        offset = values["x0_offset"]
        nj = base.joints
        x0 = tuple(v + offset for v in base.x0[:nj]) + tuple(base.x0[nj:])
        faults = ((Fault(values["actuator"], values["fault_time"], values["loss"]),)
                  if values["loss"] > 0 else ())
        scenario = dataclasses.replace(
            base, name=f"{self.name}#{draw}", seed=seed, x0=x0,
            noise=(NoisePhase(0.0, values["process"], values["measurement"]),), faults=faults,
            detector=Detector(self.threshold, base.detector.warmup), sensors=())
        return scenario, values

    def runs_of_chunk(self, index: int) -> range:
        return range(index * self.chunk, min((index + 1) * self.chunk, self.runs))


def load_spec(name_or_path: str | Path, joints: int = N_JOINTS) -> CampaignSpec:
    """A packaged campaign spec by name or a TOML file by path, checked whole, for an arm of
    ``joints``: a grid campaign's base scenario read for that arm, a family's taken to it."""
    return spec_from_dict(*_spec_document(str(name_or_path), ()), joints=joints)


def _spec_document(text: str, chain: tuple[str, ...]) -> tuple[dict, str]:
    """The spec ``text`` with what it ``extends`` filled in: the parent's keys, overridden by
    its own (tables key by key). A parent is a packaged spec or a file (relative to the
    extending file's folder)."""
    data, where = load_packaged_or_file(text, "campaigns", PACKAGED_CAMPAIGNS, "campaign spec")
    parent = data.get("extends")
    if parent is None:
        return data, where
    if not isinstance(parent, str) or not parent:
        raise InputError(f"{where}: extends: expected the name or file of a campaign spec,"
                         f" got {parent!r}")
    if parent not in PACKAGED_CAMPAIGNS and text not in PACKAGED_CAMPAIGNS:
        parent = str(Path(where).parent / parent)
    if parent in chain + (text,) or len(chain) >= 8:
        raise InputError(f"{where}: extends: {parent!r} leads back to itself (expected a chain"
                         " of at most 8 specs without a cycle)")
    base, _ = _spec_document(parent, chain + (text,))
    merged = {**base, **data, "name": data.get("name", Path(where).stem)}
    for table in ("grid", "random", "family"):
        if isinstance(base.get(table), dict) and isinstance(data.get(table), dict):
            merged[table] = {**base[table], **data[table]}
    merged.pop("extends")
    return merged, where


def _strings(root: TableReader, name: str, default: tuple[str, ...],
             allowed: tuple[str, ...]) -> tuple[str, ...]:
    if name not in root.table:
        return default
    value = root.table[name]
    if (not isinstance(value, list) or not value or not all(v in allowed for v in value)
            or len(set(value)) != len(value)):  # only names are hashed
        raise root.fail(name, "a non-empty list of distinct names from "
                        + ", ".join(repr(a) for a in allowed))
    return tuple(value)


def _axis_limits(axis: str, warmup: float, duration: float, joints: int
                 ) -> tuple[float, float, str]:
    """(low, high, what) of an axis's values."""
    return {"actuator": (1, joints, f"an actuator 1..{joints}"),
            "loss": (0.0, 0.999, "a loss in [0, 1)"),
            "fault_time": (warmup, duration, f"a time in [{warmup:g}, {duration:g}] s (after"
                           " the warm-up, before the end)"),
            "process": (0.0, 1.0, "a variance in [0, 1]"),
            "measurement": (1e-12, 1.0, "a variance in [1e-12, 1]"),
            "x0_offset": (-1.0, 1.0, "an angle offset in [-1, 1] rad")}[axis]


def _base_scenario(base_name: str, joints: int, family: bool, where: str) -> Scenario:
    """A spec's base scenario for an arm of ``joints``: written for it, or, for a family (which
    draws the pose, reference and faults: Scenario.for_joints), for the A465. A grid
    varies its base's own, so a base written for the A465 is refused on another arm."""
    try:
        return load_scenario(base_name, joints=joints)
    except InputError as sized:
        if joints == N_JOINTS:
            raise
        try:
            base = load_scenario(base_name)
        except InputError:
            raise sized from None
    if family:
        return base
    raise InputError(f"{where}: base: {base_name!r} is written for {N_JOINTS} joints, the arm"
                     f" has {joints}: expected a base scenario written for the arm (vectors of"
                     f" {joints}) or a family campaign (such as generalisation)")


def spec_from_dict(data: dict, where: str, joints: int = N_JOINTS) -> CampaignSpec:
    root = TableReader(data, where)
    root.reject_unknown(TOP_KEYS)
    name = root.output_name(Path(where).stem)
    description = data.get("description", "")
    if not isinstance(description, str):
        raise root.fail("description", "a string")
    base_name = data.get("base", "paper-table2")
    if not isinstance(base_name, str):
        raise root.fail("base", "a scenario name or file")
    base = _base_scenario(base_name, joints, "family" in data, where)
    duration = root.number("duration", base.duration, low=0.01, high=3600.0)  # as a scenario's
    warmup = root.number("warmup", base.detector.warmup, low=0.0, high=duration)
    base = dataclasses.replace(base, duration=duration,
                               detector=Detector(base.detector.threshold, warmup))
    controllers = _strings(root, "controllers", ("hrftc",), RUNNERS)
    estimator = root.choice("estimator", "ajukf", CLOSED_LOOP_ESTIMATORS)
    threshold = (root.number("threshold", 0.0, low=0.0, low_open=True, high=1.0)
                 if "threshold" in data else None)
    repeats = root.integer("repeats", 1, low=1, high=MAX_RUNS)
    seed = root.integer("seed", 1, low=0, high=2 ** 32 - 1)
    chunk = root.integer("chunk", 32, low=1, high=4096)
    metrics = _strings(root, "metrics", DEFAULT_METRICS, tuple(METRICS))

    grid_table, random_table = root.sub("grid"), root.sub("random")
    grid_table.reject_unknown(AXES)
    random_table.reject_unknown(AXES)
    grid, random = {}, {}
    for axis in AXES:
        low, high, what = _axis_limits(axis, warmup, duration, joints)
        if axis in grid_table.table:
            if axis in random_table.table:
                raise InputError(f"{where}: {axis}: in both [grid] and [random] (expected one)")
            values = grid_table.vector(axis, (), low=low, high=high, min_size=1,
                                       max_size=10_000)
            if axis == "actuator":
                if any(v != int(v) for v in values):
                    raise grid_table.fail(axis, f"a list of actuators 1..{joints}")
                values = tuple(int(v) for v in values)
            grid[axis] = values
        elif axis in random_table.table:
            if axis == "actuator":
                raise random_table.fail(axis, "no random range (list the actuators in [grid])")
            pair = random_table.vector(axis, (), size=2, low=low, high=high)
            if pair[0] > pair[1]:
                raise random_table.fail(axis, f"[low, high] with low <= high ({what})")
            if axis in LOG_UNIFORM and pair[0] <= 0:
                raise random_table.fail(axis, "[low, high] with low > 0 (drawn log-uniform)")
            random[axis] = pair
    if not warmup < duration:
        raise root.fail("warmup", f"a warm-up shorter than the duration ({duration:g} s)")
    family = None
    if "family" in data:
        for key in ("grid", "random", "metrics"):
            if key in data:
                raise InputError(f"{where}: {key}: a [family] spec draws whole scenarios"
                                 f" (expected no {key} beside it)")
        family = family_from_table(root.sub("family"), duration, warmup)
    if family is not None:  # the family draws the pose, reference, faults and noise
        base = base.for_joints(joints)
    spec = CampaignSpec(name, base, base_name, controllers, estimator, threshold, repeats, seed,
                        chunk, metrics, grid, random, description, family)
    if spec.runs > MAX_RUNS:
        grid_points = f"{spec.grid_points} grid points × " if grid else ""
        raise InputError(f"{where}: {'grid, ' if grid else ''}repeats: expected at most"
                         f" {MAX_RUNS} runs, got {grid_points}{repeats} repeats ×"
                         f" {len(controllers)} controllers = {spec.runs}")
    if chunk * duration > CHUNK_RUN_SECONDS:
        raise InputError(f"{where}: chunk, duration: expected at most {CHUNK_RUN_SECONDS:g} s"
                         f" of runs a chunk (chunk × duration: its runs are in memory"
                         f" together), got {chunk} × {duration:g} s")
    return spec


# -- one chunk: the batch engine's vector loop, then a row per run ----------------------------


_ENGINES: dict[str, BatchEngine] = {}  # per process: config hash -> engine (one thread)


def _engine(config: GeneratorConfig) -> BatchEngine:
    key = config.sha256()
    if key not in _ENGINES:
        _ENGINES[key] = BatchEngine(config, threads=1)
    return _ENGINES[key]


def run_chunk(spec: CampaignSpec, config: GeneratorConfig, index: int
              ) -> tuple[int, list[dict]]:
    """Chunk ``index`` of ``spec``: its runs side by side in the batch engine (one thread; the
    parallelism is across chunks), in run order: a row per run, or per run and actuator for a
    family."""
    if spec.threshold is None:
        raise ValueError("run_chunk: the spec's threshold must be resolved")
    engine = _engine(config)
    runs = list(spec.runs_of_chunk(index))
    rows: dict[int, list[dict]] = {}
    for c, law in enumerate(spec.controllers):
        mine = [run for run in runs if run % len(spec.controllers) == c]
        if not mine:
            continue
        draws = [spec.scenario(run // len(spec.controllers)) for run in mine]
        results = run_draws(engine, config, [d[0] for d in draws], law, spec.estimator,
                            spec.threshold)
        for run, (scenario, values), result in zip(mine, draws, results):
            identity = {"run": run, "draw": run // len(spec.controllers), "controller": law,
                        "seed": scenario.seed}
            if spec.family is not None:
                rows[run] = [{**identity, **row}
                             for row in family_rows(config, scenario, *result)]
                continue
            row = {**identity, **values}
            if not scenario.faults:
                row["fault_time"] = float("nan")  # drawn, but there is no fault
            row.update(run_metrics(spec, scenario, values, *result))
            rows[run] = [row]
    return index, [row for run in runs for row in rows[run]]


def run_draws(engine: BatchEngine, config: GeneratorConfig, scenarios: list[Scenario],
              law: str, estimator: str, threshold: float
              ) -> list[tuple[Truth, Estimates, ControllerLog]]:
    """The runs of one law (or ``feedforward``: the filter alone) in the batch engine's vector
    loop, a stopped run kept with its status; a feed-forward run's log has the detector's
    alarms on its estimates and the nominal law's weight (φ1 = 1)."""
    if law != "feedforward":
        return batch_closed_loops(engine, config, scenarios, law, estimator, threshold,
                                  lanes=True, keep_states=False, stopped=True)
    out = []
    for scenario, (truth, estimates) in zip(
            scenarios, batch_estimations(engine, config, scenarios, estimator, lanes=True,
                                         stopped=True)):
        alarm = alarms(estimates, truth.t, threshold, scenario.detector.warmup)
        ones = np.ones(len(truth.t))
        out.append((truth, estimates, ControllerLog(ones, 0 * ones, alarm)))
    return out


def run_metrics(spec: CampaignSpec, scenario: Scenario, values: dict, truth: Truth,
                estimates: Estimates, log: ControllerLog) -> dict:
    """The columns of :data:`METRICS` the spec collects for one run (NaN: does not apply)."""
    t, j = truth.t, values["actuator"] - 1
    warm = t >= scenario.detector.warmup - 1e-12
    faulted = bool(scenario.faults)
    onset = values["fault_time"] if faulted else np.inf
    after = t >= onset - 1e-12
    residual = estimates.residual
    outcomes = actuator_outcomes(scenario, t, log.alarm, estimates.x_hat)
    _, detected, estimate, _ = outcomes[j]
    nan = float("nan")
    out: dict = {"finite": int(np.all(np.isfinite(estimates.x_hat)))}
    if "detection" in spec.metrics:
        window = after & (t < onset + DETECTION_WINDOW - 1e-12)
        out["detected"] = int(detected is not None)
        out["detection_delay"] = detected - onset if detected is not None else nan
        out["peak_residual_fault_50ms"] = (float(residual[window, j].max()) if faulted
                                           else nan)
    if "estimation" in spec.metrics:
        out["estimated_loss"] = estimate
        out["estimation_error"] = estimate - values["loss"]
    if "false_alarm" in spec.metrics:
        out["false_alarm"] = int(any(false_alarm for *_, false_alarm in outcomes))
        healthy = np.ones_like(log.alarm, dtype=bool)
        if faulted:
            healthy[after, j] = False  # the faulted actuator's residual rises rightly
        considered = healthy & warm[:, None]
        out["peak_residual_healthy"] = float(np.where(considered, residual, -np.inf).max())
    if "tracking" in spec.metrics:
        error = truth.x[:, :truth.rho.shape[1]] - truth.theta_ref

        def rms(mask):
            return float(np.sqrt(np.mean(error[mask] ** 2))) if mask.any() else nan

        out["tracking_rms_before"] = rms(warm & ~after)
        out["tracking_rms_after"] = rms(after) if faulted else nan
        out["tracking_rms_second_after"] = (rms(after & (t < onset + 1.0 - 1e-12)) if faulted
                                            else nan)
    if "torque" in spec.metrics:
        tau = np.abs(truth.tau[:-1])
        out["peak_torque"] = float(tau.max())
        # NaN also for a fault after the run's last sample (a spec's fault_time may be there)
        out["peak_torque_after"] = (float(tau[after[:-1]].max()) if faulted and after[:-1].any()
                                    else nan)
        # the largest over the actuators, before the fault and from it on
        shares = torque_sample_to_sample(truth.tau[:-1], after[:-1], warm[:-1])
        for name, share in zip(("before", "after"), shares):
            out[f"torque_sample_to_sample_{name}"] = max(share) if share else nan
    if "recovery" in spec.metrics:
        # the run's summary: from the fault until the faulted joint's error is back to its
        # usual level (docs/interfaces.md; inf: never within the run), and ∫‖τ‖² dt in the
        # second after it
        out["recovery_time"] = out["effort_second_after"] = nan
        fault = control_summary(scenario, truth, log)["faults"][0] if faulted else {}
        if fault.get("effort_next_second") is not None:  # the fault came within the run
            recovery = fault["recovery_time"]
            out["recovery_time"] = math.inf if recovery is None else recovery
            out["effort_second_after"] = fault["effort_next_second"]
    return out


def family_rows(config: GeneratorConfig, scenario: Scenario, truth: Truth,
                estimates: Estimates, log: ControllerLog) -> list[dict]:
    """The rows of one family run, one per actuator (:data:`FAMILY_COLUMNS`; NaN: does not
    apply). A healthy actuator's row has loss 0; ``false_alarm`` is an alarm of the actuator
    while healthy (before its fault, or at all without one), ``false_alarms`` the number of
    such alarms that began (rising edges), ``healthy_time`` the seconds it was healthy with
    the detector armed; the excitation (:mod:`hrftc_gen.studies.excitation`) of a fault over
    the 30 ms, 50 ms and 1 s after it; the noise columns are the run's (its first levels,
    largest levels, number of changes and the largest factor of one change); ``torque_sample_to_sample`` is the
    actuator's share over the run after the warm-up
    (:func:`~hrftc_gen.run.sim.torque_sample_to_sample`)."""
    t, Te = truth.t, truth.t[1] - truth.t[0]
    warm = t >= scenario.detector.warmup - 1e-12
    arm = config.plant()
    outcomes = actuator_outcomes(scenario, t, log.alarm, estimates.x_hat)
    phases = sorted(scenario.noise, key=lambda p: p.start)
    q = np.array([p.process for p in phases])
    r = np.array([p.measurement for p in phases])
    def largest_factor(levels):
        return float(np.max(np.abs(np.diff(np.log(levels))), initial=0.0))
    noise = {"process": q[0], "measurement": r[0], "process_max": q.max(),
             "measurement_max": r.max(), "noise_changes": len(phases) - 1,
             "process_change": float(np.exp(largest_factor(q))),
             "measurement_change": float(np.exp(largest_factor(r))),
             "glitches": len(scenario.sensors)}
    error = truth.x[:, :truth.rho.shape[1]] - truth.theta_ref
    shared = {"finite": int(np.all(np.isfinite(estimates.x_hat))), "status": truth.status,
              "tracking_rms": float(np.sqrt(np.mean(error[warm] ** 2))),
              "peak_torque": float(np.nanmax(np.abs(truth.tau[:-1]))), **noise}
    residual = estimates.residual
    nan, rows = float("nan"), []
    smoothness, _ = torque_sample_to_sample(truth.tau[:-1], np.zeros(len(t) - 1, dtype=bool),
                                            warm[:-1])
    for j, (fault, detected, estimate, _) in enumerate(outcomes):
        healthy = warm & (t < (fault.time - 1e-12 if fault else np.inf))
        alarm = log.alarm[:, j] & healthy
        onsets = np.flatnonzero(alarm & ~np.concatenate([[False], alarm[:-1]]))
        row = {"actuator": j + 1, "fault_time": fault.time if fault else nan,
               "loss": fault.loss if fault else 0.0,
               "nearest_fault": min((abs(f.time - fault.time) for f in scenario.faults
                                     if fault and f.actuator != fault.actuator), default=nan),
               "faults": len(scenario.faults),
               "detected": int(detected is not None) if fault else nan,
               "detection_delay": detected - fault.time if detected is not None else nan,
               "estimated_loss": estimate, "estimation_error": estimate - (fault.loss if fault
                                                                           else 0.0),
               "false_alarm": int(onsets.size > 0), "false_alarms": int(onsets.size),
               "first_false_alarm": float(t[onsets[0]]) if onsets.size else nan,
               "healthy_time": float(np.sum(healthy) * Te),
               "peak_residual_healthy": float(residual[healthy, j].max()) if healthy.any()
               else nan, **shared,
               "torque_sample_to_sample": smoothness[j] if smoothness else nan}
        excitation = (fault_excitation(arm, t, truth.x, truth.tau, truth.process,
                                       truth.measurement, fault.actuator, fault.time, fault.loss)
                      if fault else {})
        for window in ("30ms", "50ms", "1s"):
            row[f"excitation_{window}"] = excitation.get(window, nan)
        rows.append(row)
    return rows


def rate_upper_bound(events: int, exposure: float, confidence: float = 0.95) -> float:
    """The exact upper confidence bound of a Poisson rate from ``events`` counted over
    ``exposure`` (hours, say): Clopper and Pearson's bound in the limit of many short trials
    (Garwood, 1936), χ²(confidence; 2 events + 2) / 2 over the exposure. Zero events in 30
    hours bound the rate by 3.0 / 30 = 0.1 an hour at 95 %."""
    if exposure <= 0:
        return float("inf")
    return float(chi2.ppf(confidence, 2 * events + 2) / 2 / exposure)


# -- the table: a file per chunk, merged at the end -------------------------------------------


def _cell(value) -> str:
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        return str(int(value))
    if isinstance(value, str):
        return value
    value = float(value)
    return "" if math.isnan(value) else repr(value)  # repr: the exact double back on reading


def table_text(columns: tuple[str, ...], rows: list[dict], header: bool = True) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    if header:
        writer.writerow(columns)
    for row in rows:
        writer.writerow([_cell(row[c]) for c in columns])
    return buffer.getvalue()


def read_table(path: str | Path) -> dict[str, np.ndarray]:
    """A campaign table as columns: numbers as float arrays (empty cells NaN), text as is."""
    with open(path, newline="") as handle:
        reader = csv.reader(handle)
        header = next(reader)
        cells = list(zip(*reader)) or [()] * len(header)
    table = {}
    for name, column in zip(header, cells):
        if name == "controller":
            table[name] = np.array(column, dtype=str)
        else:
            table[name] = np.array([float(v) if v else np.nan for v in column], dtype=float)
    return table


def _chunk_path(out_dir: Path, index: int) -> Path:
    return out_dir / CHUNKS / f"chunk-{index:06d}.csv"


def _checksum_path(out_dir: Path, index: int) -> Path:
    """The chunk's sha256, in ``sha256sum``'s format (``sha256sum -c`` checks it)."""
    return _chunk_path(out_dir, index).with_suffix(".sha256")


class _UnusableChunk(Exception):
    """A chunk file that is not what the campaign wrote there; the message says how."""


def _chunk_rows(out_dir: Path, spec: CampaignSpec, index: int) -> bytes:
    """The rows of chunk ``index`` (its bytes after the header), checked: as many as the chunk's
    runs make, and the file's sha256 the one recorded when it was written."""
    path = _chunk_path(out_dir, index)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise _UnusableChunk(f"unreadable ({exc.strerror})") from None
    rows = data.partition(b"\n")[2]
    count, expected = rows.count(b"\n"), spec.rows_of_chunk(index)  # no cell holds a newline
    if count != expected:
        raise _UnusableChunk(f"{count} of {expected} rows")
    try:
        recorded = _checksum_path(out_dir, index).read_text().split()[0]
    except (OSError, ValueError, IndexError):  # absent, unreadable or empty
        raise _UnusableChunk("no checksum recorded") from None
    if hashlib.sha256(data).hexdigest() != recorded:
        raise _UnusableChunk("its sha256 differs from the one recorded when it was written")
    return rows


def _record(spec: CampaignSpec, config: GeneratorConfig) -> dict:
    """What ``campaign.json`` holds, as read back (JSON has lists where the spec has tuples)."""
    return json.loads(json.dumps({"spec": spec.as_dict(),
                                  "generator_config_sha256": config.sha256(),
                                  "columns": list(spec.columns)}))


def prepare_folder(out_dir: Path, spec: CampaignSpec, config: GeneratorConfig) -> list[int]:
    """Check ``out_dir`` (new, empty, or this campaign's) and return the chunks still to run:
    those not written and those whose file is not as written (:func:`_chunk_rows`; said on
    stderr). Writes nothing: the first finished chunk creates the folder."""
    check_writable(out_dir)
    record = _record(spec, config)
    if out_dir.exists():
        if not out_dir.is_dir():
            raise InputError(f"{out_dir}: is a file, expected a campaign folder")
        mine = out_dir / SPEC_FILE
        if mine.exists():
            try:
                theirs = json.loads(mine.read_text())
            except (OSError, ValueError):
                theirs = None
            if {k: v for k, v in (theirs or {}).items() if k != "generator_version"} != record:
                raise InputError(f"{out_dir}: holds another campaign (its {SPEC_FILE} differs"
                                 " from this spec and config); expected a new folder or this"
                                 " campaign's")
        elif any(out_dir.iterdir()):
            raise InputError(f"{out_dir}: refusing to write into a folder that is not a"
                             " campaign's (expected an empty folder or one this command wrote)")
    todo = []
    for index in range(spec.chunks):
        if not _chunk_path(out_dir, index).exists():
            todo.append(index)
            continue
        try:
            _chunk_rows(out_dir, spec, index)
        except _UnusableChunk as problem:
            print(f"chunk {index}: {problem}, re-running", file=sys.stderr)
            todo.append(index)
    return todo


def _write_chunk(out_dir: Path, spec: CampaignSpec, config: GeneratorConfig, index: int,
                 rows: list[dict]) -> None:
    if not (out_dir / SPEC_FILE).exists():
        record = {**_record(spec, config), "generator_version": __version__}
        write_file(out_dir / SPEC_FILE, (json.dumps(record, indent=2) + "\n").encode())
    data, path = table_text(spec.columns, rows).encode(), _chunk_path(out_dir, index)
    # The checksum first: a chunk file once there has its checksum beside it (a kill between
    # the two leaves a checksum without its chunk, or beside the chunk it replaces: re-run).
    write_file(_checksum_path(out_dir, index),
               f"{hashlib.sha256(data).hexdigest()}  {path.name}\n".encode())
    write_file(path, data)


def merge_chunks(out_dir: Path, spec: CampaignSpec) -> Path:
    """runs.csv: every chunk's rows in run order, each checked as it is read (a chunk changed
    since it was checked is an error, never merged); written whole, with as many rows as the
    spec's runs make."""
    parts = []
    for index in range(spec.chunks):
        try:
            parts.append(_chunk_rows(out_dir, spec, index))
        except _UnusableChunk as problem:
            raise InputError(f"{_chunk_path(out_dir, index)}: {problem} (it changed while the"
                             " campaign ran; run the campaign again to redo it)") from None
    rows = b"".join(parts)
    count, expected = rows.count(b"\n"), spec.runs * spec.rows_per_run
    if count != expected:  # not an assert: python -O would drop it
        raise RuntimeError(f"merge_chunks: {count} rows, expected {expected}")
    target = out_dir / TABLE_FILE
    write_file(target, table_text(spec.columns, []).encode() + rows)
    return target


def _progress(total: int, done: int, enabled: bool):
    from tqdm import tqdm
    return tqdm(total=total, initial=done, unit="chunk", disable=not enabled,
                file=sys.stderr, dynamic_ncols=True, smoothing=0.1)


def run_campaign(spec: CampaignSpec, out_dir: str | Path, config: GeneratorConfig | None = None,
                 *, workers: int | None = None, scheduler: str | None = None,
                 progress: bool = True) -> Path:
    """Run the chunks of ``spec`` not yet in ``out_dir``, writing each as it finishes, then the
    table. ``scheduler``: a dask.distributed scheduler's address, else a local process pool of
    ``workers`` processes (all cores by default; 1: in this process)."""
    if spec.runs > MAX_RUNS:  # spec_from_dict checks a file's; calibrate makes one from hours
        raise InputError(f"{spec.name}: {spec.runs} runs: expected at most {MAX_RUNS}")
    config = config or GeneratorConfig()
    out_dir = Path(out_dir)
    todo = prepare_folder(out_dir, spec, config)
    for stale in out_dir.glob(f"{CHUNKS}/*.partial"):  # a chunk killed while being written
        stale.unlink()
    bar = _progress(spec.chunks, spec.chunks - len(todo), progress)
    try:
        for index, rows in _chunks(spec, config, todo, workers, scheduler):
            _write_chunk(out_dir, spec, config, index, rows)
            bar.update(1)
    finally:
        bar.close()
    return merge_chunks(out_dir, spec)


def _chunks(spec, config, todo, workers, scheduler):
    """(index, rows) of each chunk in ``todo`` as it finishes, wherever it runs."""
    if not todo:
        return
    if scheduler is not None:
        yield from _dask_chunks(spec, config, todo, scheduler)
        return
    workers = workers or os.cpu_count() or 1
    if workers == 1 or len(todo) == 1:
        for index in todo:
            yield run_chunk(spec, config, index)
        return
    compiled_library(config)  # compile once, before the workers look for the library
    with _local_pool(min(workers, len(todo))) as pool:
        futures = [pool.submit(run_chunk, spec, config, index) for index in todo]
        try:
            for future in as_completed(futures):
                yield future.result()
        except BaseException:
            for future in futures:
                future.cancel()
            raise


#: prctl's option: the signal the kernel sends a process when its parent dies (linux/prctl.h).
PR_SET_PDEATHSIG = 1


def _local_pool(workers: int) -> ProcessPoolExecutor:
    """A process pool whose workers die with this process, however it dies (``kill -9``
    leaves it no moment to stop them). On Linux the kernel sends each worker SIGKILL when its
    parent goes (:func:`_die_with_parent`): nothing polls, and it reaches a worker deep in the
    C engine. The workers are forked, as by default on Linux up to Python 3.13, so that this
    process is their parent (under forkserver, the default from 3.14, the server would be)
    and they start at once on the modules already imported (spawned, each would import them
    again: 1.4 s and 115 MB here). Elsewhere, a pool as the platform makes it."""
    if sys.platform != "linux":
        return ProcessPoolExecutor(workers)
    return ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork"),
                               initializer=_die_with_parent, initargs=(os.getpid(),))


def _die_with_parent(parent: int) -> None:
    """A worker's first act (Linux): be killed when ``parent`` exits. The kernel's parent is
    the thread that forked the worker: the one running the campaign, which outlives the pool."""
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl.argtypes = [ctypes.c_int] + [ctypes.c_ulong] * 4
    if libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG)")
    if os.getppid() != parent:  # it died before the prctl: no signal will come
        os._exit(1)


def _dask_chunks(spec, config, todo, scheduler):
    try:
        from distributed import Client, as_completed as dask_completed
    except ImportError:
        raise InputError("--scheduler needs dask.distributed (pip install"
                         " \"hrftc-gen[cluster]\")") from None
    try:
        client = Client(scheduler, timeout="10s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise InputError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
    with client:
        compiled_library(config)
        futures = client.map(run_chunk, [spec] * len(todo), [config] * len(todo), todo,
                             pure=False)
        for future in dask_completed(futures):
            yield future.result()
