"""The detector's threshold for a false-alarm rate per hour of healthy operation, with the
rate's confidence bound from the counts, and Monte-Carlo checks of the packaged scenarios.

The paper picks its threshold "by trial and error" from fault-free runs. Here a healthy
campaign (a family spec without faults, :mod:`hrftc_gen.run.family`; by default
``generalisation-healthy-tuning``, the tuning seeds) runs for a stated number of hours with the
detector out of reach (threshold 1: the nominal law throughout, as an arm runs until its first
alarm), and each run keeps the largest residual of its healthy actuators after the warm-up. A
run raises an alarm at a threshold h exactly when that peak exceeds h, so one campaign gives,
for every h, the count k of runs that would have alarmed among n runs of T hours armed. The
per-run probability is bounded by Clopper and Pearson's exact interval, and the rate per hour
by the Poisson rate of that probability, −ln(1 − p) / T; the threshold is the least h on the
grid :data:`THRESHOLDS` whose upper bound meets the rate asked for. Nothing is fitted: with no
alarm in H hours the bound is −ln(0.05) / H ≈ 3 / H, so a rate of 1 per 10 hours needs 30
hours of runs, which is what ``--hours`` defaults to for it (at least :data:`DEFAULT_HOURS`).

The threshold is the residual's, ρ̂ less three standard deviations (a lower confidence bound
of the loss): it sets the least loss the detector reports. How readily the loss-jump test
jumps, the other side of the false-alarm rate, is the generator config's (``[filter]
jump_threshold``, ``jump_confirm``; docs/estimation.md measures the trade-off). When no
threshold up to :data:`THRESHOLDS`' last meets the rate, calibrate says so and writes nothing.

``validate`` runs fresh seeds of the packaged paper scenarios in closed loop (HRFTC) and open
loop at a threshold: false alarms, detection delays and loss errors.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
from scipy.stats import beta

from .. import __version__
from ..run.batch import BatchEngine
from .campaign import (DETECTION_WINDOW, MAX_RUNS, CampaignSpec, read_table, run_campaign,
                       run_draws)
from ..symbolic.config import GeneratorConfig
from ..errors import InputError
from ..run.scenario import load_scenario
from ..run.sim import actuator_outcomes
from ..tomlfile import read_text

DETECTOR_FILE = "detector.json"
VALIDATION_SEED_BASE = 200_000
#: Hours of healthy runs calibrate runs at least: a rate of several alarms an hour needs
#: hours of them for its bound to come near the count (with 30 alarms in 5 hours the 95 %
#: bound is 1.3 times the rate).
DEFAULT_HOURS = 5.0
#: The thresholds calibrate considers: the least loss, at three standard deviations, the
#: detector should report.
THRESHOLDS = tuple(float(v) for v in np.round(np.arange(0.01, 0.2001, 0.005), 3))
#: Scenarios the validation runs: the paper's two fault scenarios.
VALIDATED = ("paper-table2", "paper-table4")


def packaged_detector_path():
    import importlib.resources
    return importlib.resources.files("hrftc_gen") / DETECTOR_FILE


def load_threshold(path: str | Path | None = None) -> float:
    """The threshold in ``path`` (a calibrate output), or the packaged calibration's."""
    where = path or "packaged " + DETECTOR_FILE
    try:
        data = json.loads(read_text(path if path is not None else packaged_detector_path(),
                                    "a JSON file written by `hrftc-gen calibrate`"))
        threshold = float(data["threshold"])
    except (ValueError, KeyError, TypeError, RecursionError):
        raise InputError(f"{where}: expected a JSON file written by `hrftc-gen calibrate` with"
                         " a numeric 'threshold'") from None
    if not 0 < threshold < 1:
        raise InputError(f"{where}: threshold: expected a number in (0, 1), got {threshold}")
    return threshold


def rate_bound(alarmed: int, runs: int, hours_per_run: float, confidence: float) -> float:
    """The upper ``confidence`` bound of the false alarms per hour when ``alarmed`` of ``runs``
    runs of ``hours_per_run`` raised one: Clopper and Pearson's bound of the per-run
    probability, as the rate of a Poisson process over a run."""
    if runs == 0:
        return math.inf
    p = 1.0 if alarmed >= runs else float(beta.ppf(confidence, alarmed + 1, runs - alarmed))
    return math.inf if p >= 1 else -math.log1p(-p) / hours_per_run


def hours_needed(rate: float, confidence: float) -> float:
    """The hours of healthy runs without an alarm whose bound reaches ``rate``."""
    return -math.log(1 - confidence) / rate


def healthy_runs(spec: CampaignSpec, hours: float) -> CampaignSpec:
    """``spec`` (a family without faults) with enough draws for ``hours`` armed, the detector
    out of reach and the first law alone."""
    if spec.family is None or spec.family.faults != (0, 0):
        raise InputError(f"{spec.name}: expected a family spec without faults (its [family]"
                         " faults = [0, 0]), such as generalisation-healthy-tuning")
    armed = spec.base.duration - spec.base.detector.warmup
    repeats = max(1, math.ceil(hours * 3600 / armed))
    if repeats > MAX_RUNS:
        raise InputError(f"{spec.name}: {hours:.3g} hours armed (--hours, or what"
                         " --false-alarm-rate needs at the confidence) would be"
                         f" {repeats:.3g} runs of {armed:g} s; expected at most {MAX_RUNS:,}"
                         f" runs ({MAX_RUNS * armed / 3600:,.0f} hours)")
    return dataclasses.replace(spec, name=f"{spec.name}-calibration", threshold=1.0,
                               controllers=spec.controllers[:1], repeats=repeats)


def calibrate(spec: CampaignSpec, false_alarm_rate: float, out_dir: str | Path, *,
              hours: float | None = None, confidence: float = 0.95,
              config: GeneratorConfig | None = None, workers: int | None = None,
              scheduler: str | None = None, progress: bool = True) -> dict:
    """The threshold for ``false_alarm_rate`` (per hour) from ``hours`` of ``spec``'s healthy
    runs (default: what the rate needs, :func:`hours_needed`), and what it came from."""
    if not (false_alarm_rate > 0 and math.isfinite(false_alarm_rate)):
        raise InputError(f"--false-alarm-rate: expected a rate > 0 per hour, got"
                         f" {false_alarm_rate}")
    if not 0 < confidence < 1:
        raise InputError(f"--confidence: expected a number in (0, 1), got {confidence}")
    config = config or GeneratorConfig()
    hours = hours if hours is not None else max(DEFAULT_HOURS,
                                                hours_needed(false_alarm_rate, confidence))
    runs_spec = healthy_runs(spec, hours)
    table = read_table(run_campaign(runs_spec, Path(out_dir), config, workers=workers,
                                    scheduler=scheduler, progress=progress))
    peaks: dict[float, float] = {}
    stopped = set()
    for run, peak, status in zip(table["run"], table["peak_residual_healthy"], table["status"]):
        if status != 0:
            stopped.add(run)
        peaks[run] = max(peaks.get(run, -math.inf), peak if math.isfinite(peak) else math.inf)
    per_run = np.array([peaks[r] for r in sorted(peaks)])
    runs = int(per_run.size)
    hours_per_run = (runs_spec.base.duration - runs_spec.base.detector.warmup) / 3600
    rows = []
    for h in THRESHOLDS:
        alarmed = int(np.sum(per_run > h))
        rows.append({"threshold": h, "runs_alarmed": alarmed,
                     "rate": alarmed / (runs * hours_per_run),
                     "rate_upper": rate_bound(alarmed, runs, hours_per_run, confidence)})
    chosen = next((row for row in rows if row["rate_upper"] <= false_alarm_rate), None)
    best = min(rows, key=lambda row: row["rate_upper"])
    if chosen is None:
        raise InputError(
            f"{spec.name}: no threshold up to {THRESHOLDS[-1]:g} keeps the false alarms below"
            f" {false_alarm_rate:g} an hour at {100 * confidence:g} % confidence on"
            f" {runs * hours_per_run:.3g} hours of runs (the best, {best['threshold']:g}, is"
            f" bounded by {best['rate_upper']:.3g} an hour: {best['runs_alarmed']} of {runs}"
            " runs alarmed); expected a rate that many hours can show (the bound without an"
            f" alarm is {hours_needed(1, confidence) / (runs * hours_per_run):.3g} an hour),"
            " or a config whose loss-jump test jumps less readily ([filter] jump_confirm,"
            " jump_threshold)")
    return {
        "threshold": chosen["threshold"], "false_alarm_rate": false_alarm_rate,
        "confidence": confidence, "campaign": spec.name, "runs": runs,
        "hours": runs * hours_per_run, "runs_alarmed": chosen["runs_alarmed"],
        "rate": chosen["rate"], "rate_upper": chosen["rate_upper"],
        "runs_stopped": len(stopped), "by_threshold": rows,
        "generator_config_sha256": config.sha256(), "generator_version": __version__,
    }


def validate(runs: int, threshold: float, *, config: GeneratorConfig | None = None,
             workers: int | None = None) -> dict:
    """Fresh seeds of the paper's fault scenarios at ``threshold``, HRFTC in closed loop and
    the filter alone in open loop: false alarms, delays and loss errors."""
    config = config or GeneratorConfig()
    batch = BatchEngine(config, threads=workers)
    report = {"runs_per_scenario": runs, "threshold": threshold, "seeds":
              [VALIDATION_SEED_BASE, VALIDATION_SEED_BASE + runs - 1], "scenarios": {}}
    for name in VALIDATED:
        scenarios = [dataclasses.replace(load_scenario(name), seed=VALIDATION_SEED_BASE + i)
                     for i in range(runs)]
        for loop in ("hrftc", "feedforward"):
            results = run_draws(batch, config, scenarios, loop, "ajukf", threshold)
            delays, errors, false_runs, stopped = [], [], 0, 0
            for scenario, (truth, estimates, log) in zip(scenarios, results):
                stopped += truth.status != 0
                outcomes = actuator_outcomes(scenario, truth.t, log.alarm, estimates.x_hat)
                false_runs += any(false for *_, false in outcomes)
                for fault, detected, estimate, _ in outcomes:
                    if fault is not None:
                        delays.append(math.inf if detected is None else detected - fault.time)
                        errors.append(abs(estimate - fault.loss))
            delays, errors = np.array(delays), np.array(errors)
            found = delays[np.isfinite(delays)]
            report["scenarios"][f"{name} ({loop})"] = {
                "runs": runs, "runs_with_false_alarm": int(false_runs),
                "faults": int(delays.size), "missed": int(np.sum(~np.isfinite(delays))),
                "within_50ms": int(np.sum(delays <= DETECTION_WINDOW + 1e-9)),
                "within_30ms": int(np.sum(delays <= 0.030 + 1e-9)),
                "mean_delay": float(found.mean()) if found.size else None,
                "max_delay": float(found.max()) if found.size else None,
                "max_loss_error": float(np.nanmax(errors)) if errors.size else None,
                "loss_errors_above_0.01": int(np.sum(errors > 0.01)),
                "runs_stopped": int(stopped)}
    return report
