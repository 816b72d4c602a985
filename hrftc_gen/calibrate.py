"""The detector's threshold from fault-free Monte-Carlo runs, and Monte-Carlo checks of it.

The paper picks its threshold "by trial and error" from fault-free runs under various noises.
Here: every packaged noise setting (the packaged scenarios with their faults removed, each
distinct setting once) is run with ``runs`` random seeds; each run's peak residual max_j ρ̂j
after the warm-up is recorded. The peak of a run is the maximum of many samples, so the peaks
follow an extreme-value (Gumbel) law: it is fitted to them, and the threshold is ``margin``
(1.5) times the larger of the empirical and the fitted (1 − P) quantile, P the stated false-alarm
rate per run (the fit extrapolates to rates the runs are too few to show; the margin covers a
tail heavier than the fit's, which validation runs showed). The statistics
travel with the threshold in the JSON file the detector reads.

``validate`` runs fresh seeds of every packaged scenario, faults included, at a threshold:
false alarms, detection delays, loss errors and numerical health over all of them.

``calibrate_campaign`` (``calibrate --campaign SPEC``) does the same on the noise a campaign
spec draws (:mod:`hrftc_gen.campaign`): fault-free closed-loop runs give the threshold, the
spec's faulty runs at it the detection delay it costs.
"""

from __future__ import annotations

import json
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

from . import __version__
from .config import GeneratorConfig
from .errors import InputError
from .model import N_STATES
from .scenario import PACKAGED, Scenario, load_scenario
from .backends import engine_for
from .batch import BatchEngine
from .campaign import DETECTION_WINDOW, CampaignSpec, read_table, run_campaign
from .sim import Estimates, Truth, batch_estimations, run_estimation, summarize

DETECTOR_FILE = "detector.json"
CALIBRATION_SEED_BASE = 100_000   # calibration seeds: base + i; validation uses other seeds
VALIDATION_SEED_BASE = 200_000


def packaged_detector_path():
    import importlib.resources
    return importlib.resources.files("hrftc_gen") / DETECTOR_FILE


def load_threshold(path: str | Path | None = None) -> float:
    """The threshold in ``path`` (a calibrate output), or the packaged calibration's."""
    try:
        text = (Path(path).read_text() if path is not None
                else packaged_detector_path().read_text())
        data = json.loads(text)
        threshold = float(data["threshold"])
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except (ValueError, KeyError, TypeError):
        raise InputError(f"{path or 'packaged ' + DETECTOR_FILE}: expected a JSON file written"
                         " by `hrftc-gen calibrate` with a numeric 'threshold'") from None
    if not 0 < threshold < 1:
        raise InputError(f"{path}: threshold: expected a number in (0, 1), got {threshold}")
    return threshold


def fault_free_settings() -> list[Scenario]:
    """Each distinct noise setting of the packaged scenarios, faults removed."""
    settings, seen = [], set()
    for name in PACKAGED:
        scenario = replace(load_scenario(name), faults=())
        key = (scenario.noise, scenario.filter, scenario.reference, scenario.duration, scenario.x0)
        if key not in seen:
            seen.add(key)
            settings.append(replace(scenario, name=f"{name} (fault-free)"))
    return settings


# Each worker process keeps one engine (the compiled C, or the CasADi Functions).
_worker: dict = {}


def _init_worker(backend: str, config: GeneratorConfig) -> None:
    _worker["engine"] = engine_for(backend, config)
    _worker["config"] = config
    _worker["backend"] = backend


def _summary(scenario: Scenario, estimator: str, threshold: float, backend: str,
             truth: Truth, estimates: Estimates) -> dict:
    summary = summarize(scenario, truth, estimates, backend=backend, controller="feedforward",
                        estimator=estimator, threshold=threshold)
    after = truth.t >= scenario.detector.warmup
    summary["peak_residual"] = [float(v) for v in
                                estimates.x_hat[after, N_STATES:].max(axis=0)]
    return summary


def _run_one(job: tuple[Scenario, str, float]) -> dict:
    scenario, estimator, threshold = job
    engine, config = _worker["engine"], _worker["config"]
    truth, estimates, _ = run_estimation(engine, config, scenario, estimator,
                                         backend=_worker["backend"], threshold=threshold)
    return _summary(scenario, estimator, threshold, _worker["backend"], truth, estimates)


#: Runs the batch engine advances together per thread: a group of its vector lanes (8 with
#: AVX-512), few enough that the logs of a chunk (25 MB per 10 s AJUKF run) stay small.
BATCH_RUNS_PER_THREAD = 8


def _run_batched(jobs: list[tuple[Scenario, str, float]], config: GeneratorConfig,
                 workers: int | None) -> list[dict]:
    """The jobs in the batch engine's C loop, runs of one duration side by side on threads."""
    batch = BatchEngine(config, threads=workers)
    results: list[dict | None] = [None] * len(jobs)
    groups: dict = {}
    for i, (scenario, estimator, _) in enumerate(jobs):
        groups.setdefault((estimator, scenario.duration), []).append(i)
    chunk = BATCH_RUNS_PER_THREAD * batch.threads
    for (estimator, _), members in groups.items():
        for start in range(0, len(members), chunk):
            part = members[start:start + chunk]
            runs = batch_estimations(batch, config, [jobs[i][0] for i in part], estimator,
                                     lanes=True)
            for i, (truth, estimates) in zip(part, runs):
                scenario, _, threshold = jobs[i]
                results[i] = _summary(scenario, estimator, threshold, "c", truth, estimates)
    return results


def run_many(jobs: list[tuple[Scenario, str, float]], backend: str, config: GeneratorConfig,
             workers: int | None = None) -> list[dict]:
    """Run the jobs, results in job order: in the batch engine on ``workers`` threads for the C
    backend, else on a process pool (one engine per process)."""
    if backend == "c":
        return _run_batched(jobs, config, workers)
    workers = workers or min(len(jobs), os.cpu_count() or 1)
    if workers <= 1:
        _init_worker(backend, config)
        return [_run_one(job) for job in jobs]
    engine_for(backend, config)  # compile once, before the workers look for the library
    with ProcessPoolExecutor(workers, initializer=_init_worker,
                             initargs=(backend, config)) as pool:
        return list(pool.map(_run_one, jobs, chunksize=max(1, len(jobs) // (4 * workers))))


def gumbel_fit(maxima: np.ndarray) -> tuple[float, float]:
    """Location and scale of the Gumbel law fitted to per-run maxima by moments."""
    scale = float(np.std(maxima, ddof=1) * np.sqrt(6) / np.pi) if maxima.size > 1 else 0.0
    return float(np.mean(maxima) - 0.5772156649015329 * scale), scale


def gumbel_quantile(location: float, scale: float, probability: float) -> float:
    return location - scale * np.log(-np.log(probability))


def threshold_from_peaks(per_run: np.ndarray, false_alarm_rate: float, margin: float) -> dict:
    """margin × the (1 − rate) quantile of per-run peak residuals: the larger of the empirical
    quantile and the Gumbel fit's (which extrapolates beyond the runs there are)."""
    empirical = float(np.quantile(per_run, 1 - false_alarm_rate))
    location, scale = gumbel_fit(per_run)
    extrapolated = gumbel_quantile(location, scale, 1 - false_alarm_rate)
    quantile = max(empirical, extrapolated)
    return {"threshold": margin * quantile, "false_alarm_rate": false_alarm_rate,
            "margin": margin, "quantile_of_peaks": quantile, "empirical_quantile": empirical,
            "gumbel": {"location": location, "scale": scale, "quantile": extrapolated}}


def calibrate_campaign(spec: CampaignSpec, false_alarm_rate: float, out_dir: str | Path, *,
                       margin: float = 1.5, config: GeneratorConfig | None = None,
                       workers: int | None = None, scheduler: str | None = None,
                       progress: bool = True) -> dict:
    """The threshold from a campaign of fault-free runs, and the detection it buys.

    The spec's draws without a fault (its grid and ranges less the fault's axes; the first
    controller, with the detector out of reach: threshold 1) give each run's peak residual
    after the warm-up; the threshold follows as in :func:`calibrate`. Then the spec's faulty
    draws (its losses > 0) run at that threshold: the detection delays and false alarms it
    costs. Both are campaigns in ``out_dir`` (``fault-free/``, ``faulty/``), resumable.
    """
    if not 0 < false_alarm_rate < 1:
        raise InputError(f"--false-alarm-rate: expected a number in (0, 1), got {false_alarm_rate}")
    config = config or GeneratorConfig()
    out_dir = Path(out_dir)
    fault_axes = ("actuator", "loss", "fault_time")
    free = replace(spec, name=f"{spec.name}-fault-free", threshold=1.0,
                   controllers=spec.controllers[:1], metrics=("false_alarm",),
                   grid={**{k: v for k, v in spec.grid.items() if k not in fault_axes},
                         "loss": (0.0,)},
                   random={k: v for k, v in spec.random.items() if k not in fault_axes})
    table = read_table(run_campaign(free, out_dir / "fault-free", config, workers=workers,
                                    scheduler=scheduler, progress=progress))
    result = {**threshold_from_peaks(table["peak_residual_healthy"], false_alarm_rate, margin),
              "campaign": spec.name, "fault_free_runs": int(table["run"].size),
              "peak_residual_max": float(np.max(table["peak_residual_healthy"])),
              "generator_config_sha256": config.sha256(), "generator_version": __version__}
    if result["threshold"] >= 1.0:
        raise InputError(
            f"{spec.name}: the fault-free runs' peak residual reaches"
            f" {result['peak_residual_max']:.3g}, so {margin:g} x its"
            f" {100 * (1 - false_alarm_rate):g} % quantile is {result['threshold']:.3g} >= 1:"
            " no threshold below a total loss keeps the false-alarm rate on this noise"
            " (expected a spec whose noise ranges the detector can be calibrated for; narrow"
            " them, or calibrate band by band)")
    losses = tuple(v for v in spec.grid.get("loss", (1.0,)) if v > 0)
    if not losses and "loss" not in spec.random:
        return result
    faulty = replace(spec, name=f"{spec.name}-faulty", threshold=result["threshold"],
                     controllers=spec.controllers[:1], metrics=("detection", "false_alarm"),
                     grid={**spec.grid, "loss": losses} if "loss" in spec.grid else spec.grid)
    table = read_table(run_campaign(faulty, out_dir / "faulty", config, workers=workers,
                                    scheduler=scheduler, progress=progress))
    delays = table["detection_delay"]
    found = delays[np.isfinite(delays)]
    result["faulty"] = {
        "runs": int(delays.size), "missed": int(delays.size - found.size),
        "detected_within_50ms": int(np.sum(found <= DETECTION_WINDOW + 1e-9)),
        "delay_median": float(np.median(found)) if found.size else None,
        "delay_p90": float(np.quantile(found, 0.9)) if found.size else None,
        "delay_max": float(found.max()) if found.size else None,
        "runs_with_false_alarm": int(np.sum(table["false_alarm"])),
    }
    return result


def calibrate(runs: int, false_alarm_rate: float, *, margin: float = 1.5,
              estimator: str = "ajukf", backend: str = "c",
              config: GeneratorConfig | None = None, workers: int | None = None) -> dict:
    """The threshold and the statistics it came from, as written to detector.json."""
    if not 0 < false_alarm_rate < 1:
        raise InputError(f"--false-alarm-rate: expected a number in (0, 1), got {false_alarm_rate}")
    config = config or GeneratorConfig()
    settings = fault_free_settings()
    jobs = [(replace(s, seed=CALIBRATION_SEED_BASE + i), estimator, 1.0)
            for s in settings for i in range(runs)]
    results = run_many(jobs, backend, config, workers)
    peaks = np.array([r["peak_residual"] for r in results])  # (runs, actuators)
    per_run = peaks.max(axis=1)
    unhealthy = sum(not (r["health"]["finite"] and r["health"]["P_positive_definite"])
                    for r in results)
    return {
        **threshold_from_peaks(per_run, false_alarm_rate, margin),
        "estimator": estimator,
        "backend": backend,
        "runs": len(results),
        "settings": [s.name for s in settings],
        "seeds": [CALIBRATION_SEED_BASE, CALIBRATION_SEED_BASE + runs - 1],
        "peak_residual": {
            "per_actuator_max": [float(v) for v in peaks.max(axis=0)],
            "per_actuator_mean": [float(v) for v in peaks.mean(axis=0)],
            "per_actuator_std": [float(v) for v in peaks.std(axis=0)],
            "max": float(per_run.max()),
        },
        "per_run_peaks": [round(float(v), 6) for v in per_run],
        "unhealthy_runs": unhealthy,
        "generator_config_sha256": config.sha256(),
        "generator_version": __version__,
    }


def validate(runs: int, threshold: float, *, estimator: str = "ajukf", backend: str = "c",
             config: GeneratorConfig | None = None, workers: int | None = None) -> dict:
    """Fresh seeds of every packaged scenario at ``threshold``: the Monte-Carlo table."""
    config = config or GeneratorConfig()
    report = {"runs_per_scenario": runs, "threshold": threshold, "estimator": estimator,
              "scenarios": {}}
    jobs = [(replace(load_scenario(name), seed=VALIDATION_SEED_BASE + i), estimator, threshold)
            for name in PACKAGED for i in range(runs)]
    results = run_many(jobs, backend, config, workers)
    for name in PACKAGED:
        mine = [r for r in results if r["scenario"] == name]
        delays, errors = [], []
        for r in mine:
            for a in r["actuators"]:
                if a["fault_time"] is not None:
                    delays.append(np.inf if a["detection_delay"] is None else a["detection_delay"])
                if a["estimated_loss"] is not None:
                    errors.append(abs(a["estimated_loss"] - (a["fault_loss"] or 0.0)))
        report["scenarios"][name] = {
            "runs": len(mine),
            "runs_with_false_alarm": sum(any(a["false_alarm"] for a in r["actuators"])
                                         for r in mine),
            "missed_detections": int(np.sum(np.isinf(delays))) if delays else 0,
            "max_detection_delay": float(np.max(delays)) if delays else None,
            "faults": len(delays),
            "detected_within_50ms": (int(np.sum(np.array(delays) <= DETECTION_WINDOW))
                                     if delays else 0),
            "mean_detection_delay": (float(np.mean([d for d in delays if np.isfinite(d)]))
                                     if delays and np.isfinite(delays).any() else None),
            "max_loss_error": float(np.max(errors)) if errors else None,
            "runs_not_finite": sum(not r["health"]["finite"] for r in mine),
            "runs_not_positive_definite": sum(
                not (r["health"]["P_positive_definite"] and r["health"]["Q_hat_positive_definite"]
                     and r["health"]["R_hat_positive_definite"]) for r in mine),
            "cholesky_guards_fired": sum(r["health"]["guards"]["cholesky_P"]
                                         + r["health"]["guards"]["cholesky_Pyy"] for r in mine),
        }
    return report
