"""Figures of a run, as PNG bytes (matplotlib, no display needed), drawn from its decimated
curves (:class:`~hrftc_gen.run.sim.FigureCurves`: at most ~20,000 points a curve, each bucket of
samples kept as its least and its largest value)."""

from __future__ import annotations

import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


#: Below this largest difference (rad) the NTSM-FTC and SM-FTC curves overlap on the figure:
#: about a line's width on its ±0.15 rad axes.
OVERLAP = 0.002
LAW_NAMES = {"hrftc": "HRFTC", "hinf": "H-infinity alone", "ntsm-ftc": "NTSM-FTC",
             "smc-ftc": "SM-FTC"}


def png_bytes(figure) -> bytes:
    """The figure as PNG bytes, without the matplotlib version (so figures reproduce)."""
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=110, metadata={"Software": None})
    plt.close(figure)
    return buffer.getvalue()


def _title(summary: dict) -> str:
    title = f"{summary['scenario']}: {summary['estimator'].upper()} ({summary['backend']})"
    stopped = summary.get("stopped")
    return title if stopped is None else f"{title}, stopped at {stopped['time']:g} s"


def _time_label(run) -> str:
    if run.bucket == 1:
        return "time (s)"
    return f"time (s); least and largest of every {run.bucket} samples drawn"


def _joint_axes(summary: dict):
    """A figure with one row of axes per joint of the run's arm (the A465's three: 8 × 7 in)."""
    joints = len(summary["actuators"])
    fig, axes = plt.subplots(joints, 1, sharex=True, figsize=(8, max(7.0, 1.75 * joints)),
                             squeeze=False)
    return fig, axes[:, 0]


def _mark_faults(ax, summary: dict) -> None:
    """Vertical lines at the scenario's fault times, one legend entry for them all."""
    faults = sorted({a["fault_time"] for a in summary["actuators"] if a["fault_time"] is not None})
    label = f"fault{'s' if len(faults) > 1 else ''} at {', '.join(f'{f:g}' for f in faults)} s"
    for k, time in enumerate(faults):
        ax.axvline(time, color="0.4", lw=0.8, ls="-.", label=label if k == 0 else None)


def estimation_figures(run, summary: dict) -> dict[str, bytes]:
    """losses.png (Fig. 6), position_error.png (Figs. 4, 5), noise.png (Q̂, R̂ against truth)."""
    figures = {}
    title = _title(summary)
    if "rho_hat" in run.envelopes:
        fig, axes = _joint_axes(summary)
        for j, ax in enumerate(axes):
            ax.plot(*run.curve("rho", j), "k--", lw=1.2, label="true loss")
            ax.plot(*run.curve("rho_hat", j), lw=1.0, label="estimated loss")
            ax.axhline(summary["threshold"], color="tab:red", lw=0.8, ls=":", label="threshold")
            detected = summary["actuators"][j]["detected_time"]
            if detected is not None:
                ax.axvline(detected, color="tab:green", lw=0.8, label=f"alarm {detected:.3f} s")
            ax.set_ylabel(f"rho{j + 1}")
            ax.set_ylim(-0.1, 1.05)
            ax.legend(loc="upper left", fontsize=7)
        axes[-1].set_xlabel(_time_label(run))
        axes[0].set_title(title)
        figures["losses.png"] = png_bytes(fig)

    fig, axes = _joint_axes(summary)
    t_sigma, sigma = run.curve("sigma")
    for j, ax in enumerate(axes):
        ax.plot(*run.curve("position_error", j), lw=0.6, label="estimate - truth")
        ax.plot(t_sigma, 3 * sigma, "r:", lw=0.8, label="±3σ of the measurement noise")
        ax.plot(t_sigma, -3 * sigma, "r:", lw=0.8)
        ax.set_ylabel(f"theta{j + 1} error (rad)")
        ax.set_ylim(-12 * sigma.max(), 12 * sigma.max())
        ax.legend(loc="upper right", fontsize=7)
    axes[-1].set_xlabel(_time_label(run))
    axes[0].set_title(title)
    figures["position_error.png"] = png_bytes(fig)

    fig, (ax_q, ax_r) = plt.subplots(2, 1, sharex=True, figsize=(8, 6))
    for i in range(2 * len(summary["actuators"])):
        ax_q.semilogy(*run.curve("q_hat", i), lw=0.7)
        ax_r.semilogy(*run.curve("r_hat", i), lw=0.7)
    ax_q.semilogy(*run.curve("process"), "k--", lw=1.2, label="true")
    ax_q.set_ylabel("diag Q-hat")
    ax_q.legend(loc="upper right", fontsize=7)
    ax_r.semilogy(*run.curve("measurement"), "k--", lw=1.2, label="true")
    ax_r.set_ylabel("diag R-hat")
    ax_r.set_xlabel(_time_label(run))
    ax_r.legend(loc="upper right", fontsize=7)
    ax_q.set_title(title)
    figures["noise.png"] = png_bytes(fig)
    return figures


def control_figures(run, comparisons: dict, summary: dict,
                    ftc_gap: float | None) -> dict[str, bytes]:
    """tracking.png (Fig. 7), torques.png (Fig. 8), ftc_comparison.png (Fig. 9).

    ``comparisons`` holds the curves of the same scenario under other laws, by law name; the
    figures set this run beside them where the paper does. ``ftc_gap``: the largest difference
    between the NTSM-FTC and SM-FTC runs' tracking errors after the warm-up."""
    law = summary["controller"]
    runs = {law: run, **comparisons}
    title = _title(summary)
    switches = summary["control"]["switch_to_ftc"]
    figures = {}

    fig, axes = _joint_axes(summary)
    for j, ax in enumerate(axes):
        ax.plot(*run.curve("theta_ref", j), "k--", lw=1.2, label="reference")
        for name in [name for name in ("hrftc", "hinf") if name in runs] + (
                [] if law in ("hrftc", "hinf") else [law]):
            ax.plot(*runs[name].curve("theta", j), lw=0.8, label=LAW_NAMES[name])
        _mark_faults(ax, summary)
        ax.set_ylabel(f"theta{j + 1} (rad)")
        ax.legend(loc="upper right", fontsize=7)
    axes[-1].set_xlabel(_time_label(run))
    axes[0].set_title(f"{title}: tracking")
    figures["tracking.png"] = png_bytes(fig)

    shares = summary["control"]["torque_sample_to_sample"]
    fig, axes = _joint_axes(summary)
    for j, ax in enumerate(axes):
        before, after = shares["before_switch"], shares["after_switch"]
        if before is not None and after is not None:
            smoothness = f"{before[j]:.1%} before / {after[j]:.1%} after the switch"
        elif before is not None or after is not None:  # no switch: one law throughout
            smoothness = f"{(before or after)[j]:.1%} after the warm-up"
        else:
            smoothness = ""
        smoothness = smoothness and f"; sample-to-sample part {smoothness}"
        ax.plot(*run.curve("tau", j), lw=0.6,
                label=f"tau{j + 1} ({LAW_NAMES[law]}){smoothness}")
        for k, instant in enumerate(switches):
            ax.axvline(instant, color="tab:red", lw=0.8, ls=":",
                       label="switch to the FTC law" if k == 0 else None)
        ax.set_ylabel(f"tau{j + 1}, torque (N·m)")
        ax.legend(loc="upper right", fontsize=7)
    axes[-1].set_xlabel(_time_label(run))
    phi1_min = summary["control"]["phi1_min_after_warmup"]
    axes[0].set_title(f"{title}: torques" + ("" if phi1_min is None else
                                             "\nleast weight of the H-infinity law after the"
                                             f" warm-up (phi1; 0: the FTC law alone): {phi1_min:.2f}"))
    figures["torques.png"] = png_bytes(fig)

    if "ntsm-ftc" in runs and "smc-ftc" in runs:
        fig, axes = _joint_axes(summary)
        for j, ax in enumerate(axes):
            ax.plot(*runs["smc-ftc"].curve("error", j), color="tab:blue", lw=2.4, alpha=0.45,
                    label="SM-FTC (wide, pale)")
            ax.plot(*runs["ntsm-ftc"].curve("error", j), color="black", lw=0.6, ls="--",
                    label="NTSM-FTC (thin, dashed)")
            ax.axhline(0.01, color="tab:red", lw=0.6, ls=":", label="|e| = 0.01 rad")
            ax.axhline(-0.01, color="tab:red", lw=0.6, ls=":")
            _mark_faults(ax, summary)
            ax.set_ylabel(f"e{j + 1} (rad)")
            ax.set_ylim(-0.15, 0.15)
            ax.legend(loc="upper right", fontsize=7)
        axes[-1].set_xlabel(_time_label(run))
        if ftc_gap is None:
            gap = ""
        elif ftc_gap < OVERLAP:
            gap = f"\nafter the warm-up the curves overlap within {ftc_gap:.2g} rad"
        else:
            gap = f"\nafter the warm-up they differ by up to {ftc_gap:.2g} rad"
        axes[0].set_title(f"{summary['scenario']}: NTSM-FTC against SM-FTC, tracking error{gap}")
        figures["ftc_comparison.png"] = png_bytes(fig)
    return figures
