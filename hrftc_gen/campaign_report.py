"""`hrftc-gen campaign report DIR`: the maps of a finished campaign and a Markdown summary.

From ``DIR/runs.csv`` (:mod:`hrftc_gen.campaign`) into ``DIR/report/``:

- ``detection-delay.png``: detection delay against loss size, per actuator (median and the
  10-90 % band of the detected runs; the share missed within the run written above);
- ``estimation-error.png``: |ρ̂ − ρ| a second before the end against loss size, per actuator;
- ``false-alarms.png``: the share of runs with a false alarm against the threshold, per band
  of measurement noise, and the ROC (detected within 50 ms against false alarms) the paper's
  "trial and error" stands for: one threshold a point, from each run's peak residuals;
- ``tracking.png``: the tracking RMS in the second after the fault against loss size, per
  controller (HRFTC against H∞ alone on the same draws);
- ``summary.md``: the same as tables.

The ROC is read off the closed-loop runs at the campaign's threshold: at another threshold the
peaks before the first alarm are the same, those after it would differ (the switch acts).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .campaign import DETECTION_WINDOW, SPEC_FILE, TABLE_FILE, read_table
from .errors import InputError
from .files import replace_folder

BINS = 6  # bands of a random axis (quantiles); a grid axis is shown value by value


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
    out = {"detection": [], "tracking": [], "false_alarms": []}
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
    if "tracking_rms_second_after" in t:
        for actuator in sorted(set(t["actuator"][faulted].astype(int))):
            for loss, group in _groups(t["loss"][faulted & (t["actuator"] == actuator)]):
                rows = np.flatnonzero(faulted & (t["actuator"] == actuator))[group]
                entry = {"actuator": actuator, "loss": loss}
                for law in spec["controllers"]:
                    values = t["tracking_rms_second_after"][rows][t["controller"][rows] == law]
                    entry[law] = _percentiles(values[np.isfinite(values)])
                out["tracking"].append(entry)
    if "false_alarm" in t:
        for label, band in _noise_bands(t["measurement"]):
            rows = band & mine
            out["false_alarms"].append({"noise": label, "runs": int(rows.sum()),
                                        "with_false_alarm": int(t["false_alarm"][rows].sum())})
    return out


def _figures(spec: dict, t: dict[str, np.ndarray], tables: dict) -> dict[str, bytes]:
    import io

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def png(fig) -> bytes:
        buffer = io.BytesIO()
        fig.tight_layout()
        fig.savefig(buffer, format="png", dpi=110, metadata={"Software": None})
        plt.close(fig)
        return buffer.getvalue()

    figures = {}
    actuators = sorted({row["actuator"] for row in tables["detection"]})
    if tables["detection"]:
        for name, key, scale, label in (
                ("detection-delay.png", "delay_ms", 1.0, "detection delay (ms)"),
                ("estimation-error.png", "abs_error", 1.0, "|estimated loss − loss|")):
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
            figures[name] = png(fig)
    if "peak_residual_healthy" in t:
        first = t["controller"] == spec["controllers"][0]
        thresholds = np.geomspace(1e-3, 2.0, 160)
        fig, (left, right) = plt.subplots(1, 2, figsize=(10, 3.8))
        for label, band in _noise_bands(t["measurement"]):
            rows = band & first
            peaks = t["peak_residual_healthy"][rows]
            false = np.array([np.mean(peaks > h) for h in thresholds])
            left.plot(thresholds, false, label=label)
            if "peak_residual_fault_50ms" in t:
                hit = t["peak_residual_fault_50ms"][rows & (t["loss"] > 0)]
                hit = hit[np.isfinite(hit)]
                if hit.size:
                    right.plot(false, [np.mean(hit > h) for h in thresholds], label=label)
        left.axvline(spec["threshold"], color="k", lw=0.8, ls="--", label="threshold")
        left.set_xscale("log")
        left.set_xlabel("threshold on ρ̂")
        left.set_ylabel("runs with a false alarm")
        left.legend(fontsize=8)
        right.set_xlabel("runs with a false alarm")
        right.set_ylabel(f"faults detected within {1000 * DETECTION_WINDOW:.0f} ms")
        right.set_xscale("symlog", linthresh=1e-3)
        right.set_title("ROC over the threshold")
        right.legend(fontsize=8)
        figures["false-alarms.png"] = png(fig)
    if tables["tracking"]:
        actuators = sorted({row["actuator"] for row in tables["tracking"]})
        fig, axes = plt.subplots(1, len(actuators), figsize=(4 * len(actuators), 3.4),
                                 sharey=True, squeeze=False)
        for ax, actuator in zip(axes[0], actuators):
            rows = [r for r in tables["tracking"] if r["actuator"] == actuator]
            for law in spec["controllers"]:
                ax.plot([r["loss"] for r in rows], [r[law][1] for r in rows], "o-", label=law)
            ax.set_yscale("log")
            ax.set_title(f"actuator {actuator}")
            ax.set_xlabel("loss of effectiveness ρ")
        axes[0][0].set_ylabel("tracking RMS, second after the fault (rad)")
        axes[0][0].legend(fontsize=8)
        figures["tracking.png"] = png(fig)
    return figures


def _fmt(value: float, digits: str = ".0f") -> str:
    return "-" if not np.isfinite(value) else format(value, digits)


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
                  "| measurement noise | runs | runs with a false alarm |", "|---|---|---|"]
        lines += [f"| {r['noise']} | {r['runs']} | {r['with_false_alarm']} |"
                  for r in tables["false_alarms"]]
        lines.append("")
    if tables["tracking"]:
        laws = spec["controllers"]
        lines += ["## Tracking in the second after the fault (median RMS, rad)", "",
                  "| actuator | loss | " + " | ".join(laws) + " |",
                  "|---|---|" + "---|" * len(laws)]
        for r in tables["tracking"]:
            lines.append(f"| {r['actuator']} | {r['loss']:.3g} | "
                         + " | ".join(_fmt(r[law][1], ".4f") for law in laws) + " |")
        lines.append("")
    finite = int(np.sum(t["finite"]))
    lines.append(f"Runs with every estimate finite: {finite} of {len(t['finite'])}.")
    return "\n".join(lines) + "\n"


def write_report(folder: Path) -> Path:
    """Draw ``folder``'s maps and summary into ``folder/report/`` (replaced whole)."""
    spec, table = load_campaign(folder)
    tables = summary_tables(spec, table)
    figures = _figures(spec, table, tables)
    files = dict(figures)
    files["summary.md"] = summary_markdown(spec, table, tables, sorted(figures)).encode()
    out = folder / "report"
    replace_folder(files, out, lambda path: (path / "summary.md").exists(), "a campaign report")
    return out
