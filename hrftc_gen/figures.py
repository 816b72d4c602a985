"""Figures of a run, as PNG bytes (matplotlib, no display needed)."""

from __future__ import annotations

import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .model import N_JOINTS, N_STATES  # noqa: E402


def png_bytes(figure) -> bytes:
    """The figure as PNG bytes, without the matplotlib version (so figures reproduce)."""
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=110, metadata={"Software": None})
    plt.close(figure)
    return buffer.getvalue()


def estimation_figures(truth, estimates, summary: dict, alarm: np.ndarray) -> dict[str, bytes]:
    """losses.png (Fig. 6), position_error.png (Figs. 4, 5), noise.png (Q̂, R̂ against truth)."""
    t = truth.t
    figures = {}
    title = f"{summary['scenario']}: {summary['estimator'].upper()} ({summary['backend']})"
    if estimates.x_hat.shape[1] > N_STATES:
        fig, axes = plt.subplots(N_JOINTS, 1, sharex=True, figsize=(8, 7))
        for j, ax in enumerate(axes):
            ax.plot(t, truth.rho[:, j], "k--", lw=1.2, label="true loss")
            ax.plot(t, estimates.x_hat[:, N_STATES + j], lw=1.0, label="estimated loss")
            ax.axhline(summary["threshold"], color="tab:red", lw=0.8, ls=":", label="threshold")
            detected = summary["actuators"][j]["detected_time"]
            if detected is not None:
                ax.axvline(detected, color="tab:green", lw=0.8, label=f"alarm {detected:.3f} s")
            ax.set_ylabel(f"rho{j + 1}")
            ax.set_ylim(-0.1, 1.05)
            ax.legend(loc="upper left", fontsize=7)
        axes[-1].set_xlabel("time (s)")
        axes[0].set_title(title)
        figures["losses.png"] = png_bytes(fig)

    fig, axes = plt.subplots(N_JOINTS, 1, sharex=True, figsize=(8, 7))
    sigma = np.sqrt(truth.measurement)
    for j, ax in enumerate(axes):
        ax.plot(t, estimates.x_hat[:, j] - truth.x[:, j], lw=0.6, label="estimate - truth")
        ax.plot(t, 3 * sigma, "r:", lw=0.8, label="±3σ of the measurement noise")
        ax.plot(t, -3 * sigma, "r:", lw=0.8)
        ax.set_ylabel(f"theta{j + 1} error (rad)")
        ax.set_ylim(-12 * sigma.max(), 12 * sigma.max())
        ax.legend(loc="upper right", fontsize=7)
    axes[-1].set_xlabel("time (s)")
    axes[0].set_title(title)
    figures["position_error.png"] = png_bytes(fig)

    fig, (ax_q, ax_r) = plt.subplots(2, 1, sharex=True, figsize=(8, 6))
    q_hat = np.einsum("kii->ki", estimates.Q_hat)[:, :N_STATES]
    r_hat = np.einsum("kii->ki", estimates.R_hat)
    ax_q.semilogy(t, q_hat, lw=0.7)
    ax_q.semilogy(t, truth.process, "k--", lw=1.2, label="true")
    ax_q.set_ylabel("diag Q-hat")
    ax_q.legend(loc="upper right", fontsize=7)
    ax_r.semilogy(t, r_hat, lw=0.7)
    ax_r.semilogy(t, truth.measurement, "k--", lw=1.2, label="true")
    ax_r.set_ylabel("diag R-hat")
    ax_r.set_xlabel("time (s)")
    ax_r.legend(loc="upper right", fontsize=7)
    ax_q.set_title(title)
    figures["noise.png"] = png_bytes(fig)
    return figures


def control_figures(truth, log, summary: dict, comparisons: dict) -> dict[str, bytes]:
    """tracking.png (Fig. 7), torques.png (Fig. 8), ftc_comparison.png (Fig. 9).

    ``comparisons`` holds the same scenario under other laws (Truth by law name); the figures
    set this run beside them where the paper does."""
    t = truth.t
    law = summary["controller"]
    runs = {law: truth, **comparisons}
    title = f"{summary['scenario']}: {summary['estimator'].upper()} ({summary['backend']})"
    switches = summary["control"]["switch_to_ftc"]
    figures = {}

    fig, axes = plt.subplots(N_JOINTS, 1, sharex=True, figsize=(8, 7))
    for j, ax in enumerate(axes):
        ax.plot(t, truth.theta_ref[:, j], "k--", lw=1.2, label="reference")
        for name in ("hrftc", "hinf"):
            if name in runs:
                ax.plot(t, runs[name].x[:, j], lw=0.8, label={"hrftc": "HRFTC",
                                                              "hinf": "H-infinity alone"}[name])
        if law not in ("hrftc", "hinf"):
            ax.plot(t, truth.x[:, j], lw=0.8, label=law)
        ax.set_ylabel(f"theta{j + 1} (rad)")
        ax.legend(loc="upper right", fontsize=7)
    axes[-1].set_xlabel("time (s)")
    axes[0].set_title(f"{title}: tracking")
    figures["tracking.png"] = png_bytes(fig)

    fig, axes = plt.subplots(N_JOINTS, 1, sharex=True, figsize=(8, 7))
    for j, ax in enumerate(axes):
        ax.plot(t, truth.tau[:, j], lw=0.6, label=f"tau{j + 1} ({law})")
        for k, instant in enumerate(switches):
            ax.axvline(instant, color="tab:red", lw=0.8, ls=":",
                       label="switch to the FTC law" if k == 0 else None)
        ax.set_ylabel(f"tau{j + 1}")
        ax.legend(loc="upper right", fontsize=7)
    axes[-1].set_xlabel("time (s)")
    phi1_min = summary["control"]["phi1_min_after_warmup"]
    axes[0].set_title(f"{title}: torques" + ("" if phi1_min is None
                                             else f", phi1 min {phi1_min:.2f}"))
    figures["torques.png"] = png_bytes(fig)

    if "ntsm-ftc" in runs and "smc-ftc" in runs:
        fig, axes = plt.subplots(N_JOINTS, 1, sharex=True, figsize=(8, 7))
        for j, ax in enumerate(axes):
            for name, label in (("smc-ftc", "SM-FTC"), ("ntsm-ftc", "NTSM-FTC")):
                run = runs[name]
                ax.plot(t, run.x[:, j] - run.theta_ref[:, j], lw=0.6, label=label)
            ax.axhline(0.01, color="k", lw=0.6, ls=":")
            ax.axhline(-0.01, color="k", lw=0.6, ls=":")
            ax.set_ylabel(f"e{j + 1} (rad)")
            ax.set_ylim(-0.15, 0.15)
            ax.legend(loc="upper right", fontsize=7)
        axes[-1].set_xlabel("time (s)")
        axes[0].set_title(f"{summary['scenario']}: NTSM-FTC against SM-FTC, tracking error")
        figures["ftc_comparison.png"] = png_bytes(fig)
    return figures
