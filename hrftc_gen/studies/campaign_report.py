"""`hrftc-gen campaign report DIR`: the maps of a finished campaign and a Markdown summary.

From ``DIR/runs.csv`` (:mod:`hrftc_gen.studies.campaign`) into ``DIR/report/``:

- ``detection-delay.png``: detection delay against loss size, per actuator (median and the
  10-90 % band of the detected runs; the share missed within the run written above);
- ``estimation-error.png``: |ρ̂ − ρ| a second before the end against loss size, per actuator;
- ``false-alarms.png``: the per cent of runs with a false alarm against the threshold, per
  band of measurement noise (R / I, :data:`NOISE_UNITS`), and the ROC (per cent detected within
  50 ms against per cent with a false alarm) the paper's "trial and error" stands for: one
  threshold a point, from each run's peak residuals;
- ``tracking.png``: the tracking RMS in the second after the fault against loss size, per
  controller (HRFTC against H∞ alone on the same draws);
- ``torque-smoothness.png``: the torque's sample-to-sample share after the fault (largest
  actuator) against loss size, per controller;
- ``recovery.png``, ``effort.png`` (a spec collecting ``recovery``): the recovery time and the
  effort in the second after the fault, per controller;
- ``summary.md``: the same as tables.

The ROC is read off the closed-loop runs at the campaign's threshold: at another threshold the
peaks before the first alarm are the same, those after it would differ (the switch acts).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .campaign import DETECTION_WINDOW, SPEC_FILE, TABLE_FILE, rate_upper_bound, read_table
from ..errors import InputError
from ..files import replace_folder

BINS = 6  # bands of a random axis (quantiles); a grid axis is shown value by value
#: The units of a noise level Q / I or R / I: the variance of the noise on each measured state
#: in a sample (scenario.py: Q = process · I, R = measurement · I over θ1..θ3, ω1..ω3).
NOISE_UNITS = "variance per sample: rad² on angles, (rad/s)² on velocities"


def _groups(values: np.ndarray) -> list[tuple[float, np.ndarray]]:
    """(centre, mask) per distinct value, or per quantile band when there are many."""
    finite = np.isfinite(values)
    distinct = np.unique(values[finite])
    if distinct.size <= 12:
        return [(float(v), values == v) for v in distinct]
    edges = np.unique(np.quantile(values[finite], np.linspace(0, 1, BINS + 1)))
    bands = []
    for i, (low, high) in enumerate(zip(edges[:-1], edges[1:])):
        inside = (values >= low) & ((values <= high) if i == len(edges) - 2 else (values < high))
        bands.append((float(np.median(values[inside])), inside))
    return bands


def _noise_bands(measurement: np.ndarray) -> list[tuple[str, np.ndarray]]:
    distinct = np.unique(measurement)
    if distinct.size <= 4:
        return [(f"R = {v:.0e}", measurement == v) for v in distinct]
    edges = np.quantile(measurement, [0, 1 / 3, 2 / 3, 1])
    return [(f"R in [{lo:.0e}, {hi:.0e}]",
             (measurement >= lo) & ((measurement <= hi) if i == 2 else (measurement < hi)))
            for i, (lo, hi) in enumerate(zip(edges[:-1], edges[1:]))]


def load_campaign(folder: Path) -> tuple[dict, dict[str, np.ndarray]]:
    table, record = folder / TABLE_FILE, folder / SPEC_FILE
    if not table.exists() or not record.exists():
        raise InputError(f"{folder}: not a finished campaign (expected {SPEC_FILE} and"
                         f" {TABLE_FILE}; run `hrftc-gen campaign --spec ... --out {folder}`)")
    try:
        spec = json.loads(record.read_text())["spec"]
    except (ValueError, KeyError):
        raise InputError(f"{record}: expected the campaign record this tool writes") from None
    return spec, read_table(table)


def _percentiles(values: np.ndarray) -> tuple[float, float, float]:
    if not values.size:
        return (np.nan,) * 3
    return tuple(float(v) for v in np.percentile(values, [10, 50, 90]))


def summary_tables(spec: dict, t: dict[str, np.ndarray]) -> dict:
    """The numbers behind the maps, per actuator and loss group (the first controller's runs
    for detection and estimation: the detector does not see the law until it alarms)."""
    first = spec["controllers"][0]
    mine = t["controller"] == first
    faulted = t["loss"] > 0
    out = {"detection": [], "false_alarms": [],
           "tracking": _per_law(spec, t, "tracking_rms_second_after"),
           "smoothness": _per_law(spec, t, "torque_sample_to_sample_after"),
           "recovery": _per_law(spec, t, "recovery_time"),
           "effort": _per_law(spec, t, "effort_second_after")}
    if "detected" in t:
        for actuator in sorted(set(t["actuator"][faulted & mine].astype(int))):
            for loss, group in _groups(t["loss"][faulted & mine & (t["actuator"] == actuator)]):
                rows = np.flatnonzero(mine & faulted & (t["actuator"] == actuator))[group]
                delays = t["detection_delay"][rows]
                detected = np.isfinite(delays)
                errors = (np.abs(t["estimation_error"][rows]) if "estimation_error" in t
                          else np.full(rows.size, np.nan))
                out["detection"].append({
                    "actuator": actuator, "loss": loss, "runs": int(rows.size),
                    "detected": int(detected.sum()),
                    "within_50ms": int(np.sum(delays[detected] <= DETECTION_WINDOW + 1e-9)),
                    "delay_ms": [1000 * v for v in _percentiles(delays[detected])],
                    "abs_error": _percentiles(errors[np.isfinite(errors)])})
    if "false_alarm" in t:
        for label, band in _noise_bands(t["measurement"]):
            rows = band & mine
            out["false_alarms"].append({"noise": label, "runs": int(rows.sum()),
                                        "with_false_alarm": int(t["false_alarm"][rows].sum())})
    return out


def _per_law(spec: dict, t: dict[str, np.ndarray], column: str) -> list[dict]:
    """Per actuator and loss group of the faulty runs, each controller's 10/50/90 percentiles
    of ``column`` over its finite values (none when the campaign did not collect it), and
    under ``"never"`` per controller how many are infinite (a recovery that did not come)."""
    out = []
    if column not in t:
        return out
    faulted = t["loss"] > 0
    for actuator in sorted(set(t["actuator"][faulted].astype(int))):
        for loss, group in _groups(t["loss"][faulted & (t["actuator"] == actuator)]):
            rows = np.flatnonzero(faulted & (t["actuator"] == actuator))[group]
            entry = {"actuator": actuator, "loss": loss, "never": {}}
            for law in spec["controllers"]:
                values = t[column][rows][t["controller"][rows] == law]
                entry[law] = _percentiles(values[np.isfinite(values)])
                entry["never"][law] = int(np.sum(np.isinf(values)))
            out.append(entry)
    return out


def _pyplot():
    from ..run import figures  # noqa: F401  (selects the Agg backend)
    import matplotlib.pyplot as plt
    return plt


def _png(fig) -> bytes:
    from ..run.figures import png_bytes
    fig.tight_layout()
    return png_bytes(fig)


def _figures(spec: dict, t: dict[str, np.ndarray], tables: dict) -> dict[str, bytes]:
    plt = _pyplot()
    figures = {}
    actuators = sorted({row["actuator"] for row in tables["detection"]})
    if tables["detection"]:
        maps = [("detection-delay.png", "delay_ms", 1.0, "detection delay (ms)")]
        if "estimation_error" in t:
            maps.append(("estimation-error.png", "abs_error", 1.0, "|estimated loss − loss|"))
        for name, key, scale, label in maps:
            fig, axes = plt.subplots(1, len(actuators), figsize=(4 * len(actuators), 3.4),
                                     sharey=True, squeeze=False)
            for ax, actuator in zip(axes[0], actuators):
                rows = [r for r in tables["detection"] if r["actuator"] == actuator]
                loss = [r["loss"] for r in rows]
                low, mid, high = (np.array([r[key][i] for r in rows]) * scale for i in range(3))
                ax.fill_between(loss, low, high, alpha=0.25, label="10–90 %")
                ax.plot(loss, mid, "o-", label="median")
                if key == "delay_ms":
                    ax.axhline(1000 * DETECTION_WINDOW, color="k", lw=0.8, ls="--",
                               label="50 ms")
                    for r in rows:
                        missed = r["runs"] - r["detected"]
                        if missed:
                            ax.annotate(f"{missed} missed", (r["loss"], 0), fontsize=7,
                                        rotation=90, va="bottom")
                else:
                    ax.set_yscale("log")
                ax.set_title(f"actuator {actuator}")
                ax.set_xlabel("loss of effectiveness ρ")
            axes[0][0].set_ylabel(label)
            axes[0][0].legend(fontsize=8)
            figures[name] = _png(fig)
    if "peak_residual_healthy" in t:
        first = t["controller"] == spec["controllers"][0]
        thresholds = np.geomspace(1e-3, 2.0, 160)
        fig, (left, right) = plt.subplots(1, 2, figsize=(10, 3.8))
        for label, band in _noise_bands(t["measurement"]):
            rows = band & first
            peaks = t["peak_residual_healthy"][rows]
            false = np.array([100 * np.mean(peaks > h) for h in thresholds])
            left.plot(thresholds, false, label=label)
            if "peak_residual_fault_50ms" in t:
                hit = t["peak_residual_fault_50ms"][rows & (t["loss"] > 0)]
                hit = hit[np.isfinite(hit)]
                if hit.size:
                    right.plot(false, [100 * np.mean(hit > h) for h in thresholds], label=label)
        left.axvline(spec["threshold"], color="k", lw=0.8, ls="--", label="threshold")
        left.set_xscale("log")
        left.set_xlabel("threshold on ρ̂")
        left.set_ylabel("runs with a false alarm (%)")
        legend_title = "measurement noise R / I\n(" + NOISE_UNITS + ")"
        left.legend(fontsize=8, title=legend_title, title_fontsize=8)
        right.set_xlabel("runs with a false alarm (%)")
        right.set_ylabel(f"faults detected within {1000 * DETECTION_WINDOW:.0f} ms (%)")
        right.set_xscale("symlog", linthresh=0.1)  # per cent: linear below one run in 1000
        right.set_title("ROC over the threshold")
        right.legend(fontsize=8, title=legend_title, title_fontsize=8)
        figures["false-alarms.png"] = _png(fig)
    for key, name, label in (
            ("tracking", "tracking.png", "tracking RMS, second after the fault (rad)"),
            ("smoothness", "torque-smoothness.png",
             "τ's sample-to-sample part after the fault\n(share of its RMS, largest actuator)"),
            ("recovery", "recovery.png", "recovery time after the fault (s)"),
            ("effort", "effort.png", "effort ∫‖τ‖² dt, second after the fault")):
        if not tables[key]:
            continue
        actuators = sorted({row["actuator"] for row in tables[key]})
        fig, axes = plt.subplots(1, len(actuators), figsize=(4 * len(actuators), 3.4),
                                 sharey=True, squeeze=False)
        for ax, actuator in zip(axes[0], actuators):
            rows = [r for r in tables[key] if r["actuator"] == actuator]
            for law in spec["controllers"]:
                ax.plot([r["loss"] for r in rows], [r[law][1] for r in rows], "o-", label=law)
            ax.set_yscale("log")
            ax.set_title(f"actuator {actuator}")
            ax.set_xlabel("loss of effectiveness ρ")
        axes[0][0].set_ylabel(label)
        axes[0][0].legend(fontsize=8)
        figures[name] = _png(fig)
    return figures


def _fmt(value: float, digits: str = ".0f") -> str:
    return "-" if not np.isfinite(value) else format(value, digits)


def _median_cell(row: dict, law: str) -> str:
    """A :func:`_per_law` row's median for ``law``, and how many of its runs never got there."""
    never = row["never"][law]
    return _fmt(row[law][1], ".4f") + (f" ({never} never)" if never else "")


def summary_markdown(spec: dict, t: dict[str, np.ndarray], tables: dict,
                     figures: list[str]) -> str:
    lines = [f"# Campaign `{spec['name']}`", "",
             f"{spec['runs']} closed-loop runs of {spec['duration']:g} s ({spec['base']},"
             f" estimator {spec['estimator']}, controllers {', '.join(spec['controllers'])},"
             f" threshold {spec['threshold']:.4g}, warm-up {spec['warmup']:g} s); grid"
             f" {json.dumps(spec['grid'])}, random {json.dumps(spec['random'])},"
             f" {spec['repeats']} draws per grid point, seed {spec['seed']}.", ""]
    lines += [f"![{name}]({name})" for name in figures] + [""]
    if tables["detection"]:
        first = spec["controllers"][0]
        lines += [f"## Detection and estimation ({first})", "",
                  "| actuator | loss | runs | detected | within 50 ms | delay ms p10 / p50 / p90"
                  " | abs error p50 / p90 |", "|---|---|---|---|---|---|---|"]
        for r in tables["detection"]:
            d, e = r["delay_ms"], r["abs_error"]
            lines.append(f"| {r['actuator']} | {r['loss']:.3g} | {r['runs']} | {r['detected']}"
                         f" | {r['within_50ms']} | {_fmt(d[0])} / {_fmt(d[1])} / {_fmt(d[2])}"
                         f" | {_fmt(e[1], '.4f')} / {_fmt(e[2], '.4f')} |")
        lines.append("")
    if tables["false_alarms"]:
        lines += ["## False alarms at the campaign's threshold", "",
                  f"| measurement noise R / I ({NOISE_UNITS}) | runs | runs with a false"
                  " alarm |", "|---|---|---|"]
        lines += [f"| {r['noise']} | {r['runs']} | {r['with_false_alarm']} |"
                  for r in tables["false_alarms"]]
        lines.append("")
    for key, title in (("tracking", "Tracking in the second after the fault (median RMS, rad)"),
                       ("smoothness", "The torque's sample-to-sample part after the fault"
                                      " (median share of its RMS, largest actuator)"),
                       ("recovery", "Recovery time after the fault (median of the runs"
                                    " that recovered, s; and how many never did)"),
                       ("effort", "Effort in the second after the fault (median ∫‖τ‖² dt)")):
        if not tables[key]:
            continue
        laws = spec["controllers"]
        lines += [f"## {title}", "", "| actuator | loss | " + " | ".join(laws) + " |",
                  "|---|---|" + "---|" * len(laws)]
        for r in tables[key]:
            lines.append(f"| {r['actuator']} | {r['loss']:.3g} | "
                         + " | ".join(_median_cell(r, law) for law in laws) + " |")
        lines.append("")
    finite = int(np.sum(t["finite"]))
    lines.append(f"Runs with every estimate finite: {finite} of {len(t['finite'])}.")
    return "\n".join(lines) + "\n"


def write_report(folder: Path) -> Path:
    """Draw ``folder``'s maps and summary into ``folder/report/`` (replaced whole)."""
    spec, table = load_campaign(folder)
    if "family" in spec:
        from .excitation import VISIBLE
        figures = _family_figures(spec, table, VISIBLE)
        summary = family_summary(spec, table, visible=VISIBLE)
        files = dict(figures)
        files["summary.md"] = family_markdown(spec, summary, VISIBLE, sorted(figures)).encode()
        files["summary.json"] = (json.dumps(summary, indent=2) + "\n").encode()
        out = folder / "report"
        replace_folder(files, out, lambda path: (path / "summary.md").exists(),
                       "a campaign report")
        return out
    tables = summary_tables(spec, table)
    figures = _figures(spec, table, tables)
    files = dict(figures)
    files["summary.md"] = summary_markdown(spec, table, tables, sorted(figures)).encode()
    out = folder / "report"
    replace_folder(files, out, lambda path: (path / "summary.md").exists(), "a campaign report")
    return out


# -- a family campaign: detection against excitation, false alarms against the noise --------


def _per_run(t: dict[str, np.ndarray], mask: np.ndarray, column: str) -> dict[float, float]:
    """The value of a run's ``column`` by run number (a family table has a row per actuator;
    run-level columns repeat)."""
    return {float(r): float(v) for r, v in zip(t["run"][mask], t[column][mask])}


def family_summary(spec: dict, t: dict[str, np.ndarray], *, visible: float,
                   confidence: float = 0.95) -> dict:
    """The numbers a family campaign is judged by, per controller.

    Faults: those the excitation measure calls visible within 50 ms (E over the 50 ms after
    the fault at least ``visible``), detected within 50 and 30 ms and never; those visible
    within 1 s, detected within it; the loss estimate's error over the run's last second.
    Runs with a fault: how many raised an alarm on a healthy actuator (or before a fault).
    Runs without one (healthy operation): the alarms that began, the hours armed, the rate and
    its exact upper ``confidence`` bound
    (:func:`~hrftc_gen.studies.campaign.rate_upper_bound`), also for the runs whose noise never changed.
    Runs the step stopped (status ≠ 0) are counted apart and left out of the rest."""
    armed = spec["duration"] - spec["warmup"]
    out = {}
    for law in sorted(set(t["controller"])):
        mine = (t["controller"] == law) & (t["status"] == 0)
        stopped = sorted(set(t["run"][(t["controller"] == law) & (t["status"] != 0)]))
        faulted = mine & (t["loss"] > 0)
        delay = t["detection_delay"][faulted]
        E50, E1 = t["excitation_50ms"][faulted], t["excitation_1s"][faulted]
        seen = np.isfinite(delay)
        within = {ms: seen & (delay <= ms / 1000 + 1e-9) for ms in (30, 50, 1000)}
        visible50, visible1 = E50 >= visible, E1 >= visible
        error = np.abs(t["estimation_error"][faulted][seen])
        runs = sorted(set(t["run"][mine]))
        faults_of = _per_run(t, mine, "faults")
        faulty_runs = [r for r in runs if faults_of[r] > 0]
        free_runs = [r for r in runs if faults_of[r] == 0]
        alarmed = {r: 0 for r in runs}
        for r, fa in zip(t["run"][mine], t["false_alarms"][mine]):
            alarmed[r] += int(fa)
        events = sum(alarmed[r] for r in free_runs)
        hours = len(free_runs) * armed / 3600
        changes_of = _per_run(t, mine, "noise_changes")
        steady = [r for r in free_runs if changes_of[r] == 0]
        steady_events, steady_hours = sum(alarmed[r] for r in steady), len(steady) * armed / 3600
        out[law] = {
            "faults": int(faulted.sum()), "visible": int(visible50.sum()),
            "visible_within_50ms": int(np.sum(within[50] & visible50)),
            "visible_within_30ms": int(np.sum(within[30] & visible50)),
            "visible_missed": int(np.sum(~seen & visible50)),
            "visible_in_1s": int(visible1.sum()),
            "visible_in_1s_detected": int(np.sum(within[1000] & visible1)),
            "all_within_50ms": int(np.sum(within[50])), "missed": int(np.sum(~seen)),
            "detected": int(seen.sum()),
            "loss_error_within_0.01": int(np.sum(error <= 0.01)),
            "loss_error_median": float(np.median(error)) if error.size else None,
            "loss_error_p99": float(np.quantile(error, 0.99)) if error.size else None,
            "faulty_runs": len(faulty_runs),
            "faulty_runs_with_false_alarm": sum(alarmed[r] > 0 for r in faulty_runs),
            "healthy_runs": len(free_runs), "healthy_hours": hours,
            "healthy_false_alarms": events,
            "false_alarms_per_hour": events / hours if hours else None,
            "false_alarms_per_hour_upper": rate_upper_bound(events, hours, confidence)
            if hours else None,
            "steady_hours": steady_hours, "steady_false_alarms": steady_events,
            "steady_false_alarms_per_hour_upper": rate_upper_bound(steady_events, steady_hours,
                                                                   confidence)
            if steady_hours else None,
            "confidence": confidence, "stopped_runs": len(stopped),
        }
    return out


def _family_figures(spec: dict, t: dict[str, np.ndarray], visible: float) -> dict[str, bytes]:
    plt = _pyplot()
    laws = sorted(set(t["controller"]))
    figures = {}
    faulted = (t["loss"] > 0) & (t["status"] == 0)
    if faulted.any():
        fig, axes = plt.subplots(1, len(laws), figsize=(5.2 * len(laws), 4), squeeze=False,
                                 sharey=True)
        for ax, law in zip(axes[0], laws):
            rows = faulted & (t["controller"] == law)
            E = np.maximum(t["excitation_50ms"][rows], 1e-2)
            delay = 1000 * t["detection_delay"][rows]
            missed = ~np.isfinite(delay)
            for actuator, marker in ((1, "o"), (2, "s"), (3, "^")):
                mine = t["actuator"][rows] == actuator
                ax.scatter(E[mine & ~missed], delay[mine & ~missed], s=9, marker=marker,
                           alpha=0.6, label=f"actuator {actuator}")
            ax.scatter(E[missed], np.full(missed.sum(), 2000.0), s=14, marker="x", color="k",
                       label="missed")
            ax.axvline(visible, color="k", lw=0.8, ls="--", label=f"visible: E = {visible:.0f}")
            for ms in (30, 50):
                ax.axhline(ms, color="grey", lw=0.6, ls=":")
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_ylim(0.5, 3000)
            ax.set_xlabel("excitation E over the 50 ms after the fault")
            ax.set_title(law)
        axes[0][0].set_ylabel("detection delay (ms)")
        axes[0][0].legend(fontsize=7)
        figures["detection-vs-excitation.png"] = _png(fig)
    healthy = (t["faults"] == 0) & (t["status"] == 0)
    if healthy.any():
        armed = spec["duration"] - spec["warmup"]
        fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
        runs = {}
        for r, law, q, r_, qm, rm, fa in zip(t["run"][healthy], t["controller"][healthy],
                                              t["process_max"][healthy],
                                              t["measurement_max"][healthy],
                                              t["process_change"][healthy],
                                              t["measurement_change"][healthy],
                                              t["false_alarms"][healthy]):
            entry = runs.setdefault(r, [law, q, r_, max(qm, rm), 0])
            entry[4] += fa
        table = np.array([[v[1], v[2], v[3], v[4]] for v in runs.values()])
        names = np.array([v[0] for v in runs.values()])
        for ax, column, label in ((axes[0], 0, f"largest process noise Q / I\n({NOISE_UNITS})"),
                                  (axes[1], 1,
                                   f"largest measurement noise R / I\n({NOISE_UNITS})"),
                                  (axes[2], 2, "largest factor of one noise change")):
            for law in laws:
                mine = table[names == law]
                if not mine.size:
                    continue
                edges = np.unique(np.quantile(mine[:, column], np.linspace(0, 1, BINS + 1)))
                centres, rates, uppers = [], [], []
                for i, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
                    inside = (mine[:, column] >= lo) & ((mine[:, column] <= hi)
                                                        if i == len(edges) - 2
                                                        else (mine[:, column] < hi))
                    hours = inside.sum() * armed / 3600
                    events = int(mine[inside, 3].sum())
                    centres.append(np.sqrt(lo * hi) if lo > 0 else hi)
                    rates.append(events / hours if hours else np.nan)
                    uppers.append(rate_upper_bound(events, hours))
                ax.plot(centres, rates, "o-", label=f"{law}: observed")
                ax.plot(centres, uppers, "v:", label=f"{law}: 95 % upper bound")
            ax.set_xscale("log")
            ax.xaxis.set_minor_formatter(plt.NullFormatter())  # crowded on a narrow range
            ax.set_yscale("symlog", linthresh=0.1)
            ax.set_ylim(bottom=0)  # a rate is never negative; symlog would show the other side
            ax.set_xlabel(label)
        axes[0].set_ylabel("false alarms per hour (healthy)")
        axes[0].legend(fontsize=7)
        figures["false-alarms-vs-noise.png"] = _png(fig)
    return figures


def family_markdown(spec: dict, summary: dict, visible: float, figures: list[str]) -> str:
    lines = [f"# Campaign `{spec['name']}`", "",
             f"{spec['runs']} runs of {spec['duration']:g} s drawn from the family"
             f" (seed {spec['seed']}, {spec['repeats']} draws, controllers"
             f" {', '.join(spec['controllers'])}, threshold {spec['threshold']:.4g}, warm-up"
             f" {spec['warmup']:g} s). A fault is visible within a window when its excitation"
             f" E is at least {visible:.1f}.", ""]
    lines += [f"![{name}]({name})" for name in figures] + [""]
    lines += ["| | " + " | ".join(summary) + " |", "|---|" + "---|" * len(summary)]

    def row(label, fmt):
        lines.append(f"| {label} | " + " | ".join(fmt(s) for s in summary.values()) + " |")

    def share(a, b):
        return lambda s: f"{s[a]} of {s[b]} ({100 * s[a] / s[b]:.1f} %)" if s[b] else "-"

    row("visible faults detected within 50 ms", share("visible_within_50ms", "visible"))
    row("... within 30 ms", share("visible_within_30ms", "visible"))
    row("visible faults never detected", lambda s: str(s["visible_missed"]))
    row("faults visible within 1 s, detected within it",
        share("visible_in_1s_detected", "visible_in_1s"))
    row("all faults within 50 ms", share("all_within_50ms", "faults"))
    row("loss error <= 0.01 (detected faults)", share("loss_error_within_0.01", "detected"))
    row("loss error median / 99 %", lambda s: "-" if s["loss_error_median"] is None else
        f"{s['loss_error_median']:.4f} / {s['loss_error_p99']:.4f}")
    row("runs with a fault and a false alarm", share("faulty_runs_with_false_alarm",
                                                     "faulty_runs"))
    row("healthy runs: false alarms in hours armed",
        lambda s: f"{s['healthy_false_alarms']} in {s['healthy_hours']:.2f} h")
    row("false alarms per hour (95 % upper bound)",
        lambda s: "-" if s["false_alarms_per_hour"] is None else
        f"{s['false_alarms_per_hour']:.3f} ({s['false_alarms_per_hour_upper']:.3f})")
    row("... of which runs without a noise change",
        lambda s: "-" if not s["steady_hours"] else
        f"{s['steady_false_alarms']} in {s['steady_hours']:.2f} h"
        f" (at most {s['steady_false_alarms_per_hour_upper']:.3f} an hour)")
    row("runs the step stopped", lambda s: str(s["stopped_runs"]))
    return "\n".join(lines) + "\n"
