"""How visible a loss of effectiveness is: the information the measurements carry about it.

A loss ρj scales actuator j's torque by 1 − ρj, so a jump Δρ at sample k0 changes the next
sample's velocities by b(k) Δρ, b(k) = −Te D(θ(k))⁻¹ ej τj(k), and nothing while τj = 0.
How well anyone can tell that jump from the noise is its Fisher information, which this module
computes for an ideal observer of each joint: a steady-state Kalman filter of the joint's
angle and velocity (θ(k+1) = θ + Te ω, ω(k+1) = ω + b Δρ, both measured) that knows the true
noise in force, Q = q I and R = r I per sample, and the fault's time. The innovation signature
of the jump follows that filter, s(k0 + 1) = [0; b], s(n + 1) = A (I − K) s(n) + [0; b]
(Willsky and Jones' generalised likelihood ratio), and over a window of L samples the
information about the three losses is F = Σ sᵀ S⁻¹ s (3 × 3, S the innovation covariance).
The **excitation** of a fault of actuator j is

    E = Δρ² / (F⁻¹)jj

the squared size of the jump over the variance of its best estimate with the other two losses
unknown too (joints 2 and 3 share D's 2 × 2 block: telling which of them lost is part of
seeing a loss). E is the noncentrality of the best test of the window, one that knows the
noise and the fault's time. A detector held to one false alarm in ten hours, testing three
actuators at every 1 ms sample, can afford a level α = 1 / (3.6e7 · 3) ≈ 9.3e-9 per test
(two-sided: |z| > 5.74); its test detects with probability 99 % (z = 2.33 more) once
E ≥ (5.74 + 2.33)² ≈ 65.1: a fault is *visible* within a window when its E reaches
:data:`VISIBLE`, and what lies below could not be seen at that false-alarm rate by anyone.
Coriolis and friction terms of the signature are left out (they are small over a window), so
E is the information of the rigid-body torque path.
"""

from __future__ import annotations

import functools

import numpy as np
from scipy.linalg import solve_discrete_are
from scipy.stats import norm


#: The false-alarm rate the visibility is judged at (per hour of healthy operation), the
#: sample period and the actuators tested: one test per actuator and sample.
VISIBLE_RATE, VISIBLE_TE, VISIBLE_TESTS = 0.1, 1e-3, 3
#: E at which a test at that rate detects with probability 99 %: (z(α / 2) + z(0.99))².
VISIBLE = float((norm.isf(VISIBLE_RATE * VISIBLE_TE / 3600 / VISIBLE_TESTS / 2)
                 + norm.isf(0.01)) ** 2)
#: The windows the project reports excitation over (s after the fault).
WINDOWS = {"30ms": 0.030, "50ms": 0.050, "1s": 1.0}


@functools.lru_cache(maxsize=4096)
def _ideal_filter(q: float, r: float, Te: float) -> tuple[np.ndarray, np.ndarray]:
    """(A (I − K), S⁻¹) of the steady-state filter of one joint, [θ, ω] with noise q I, r I."""
    A = np.array([[1.0, Te], [0.0, 1.0]])
    Q, R = q * np.eye(2), r * np.eye(2)
    P = solve_discrete_are(A.T, np.eye(2), Q, R)  # the predicted covariance
    S = P + R
    K = P @ np.linalg.inv(S)
    return A @ (np.eye(2) - K), np.linalg.inv(S)


def information(arm, theta: np.ndarray, tau: np.ndarray, process: np.ndarray,
                measurement: np.ndarray, Te: float, lengths: list[int]) -> list[np.ndarray]:
    """F (n × n) about unit loss jumps of the n actuators just before the first sample of
    ``theta`` (L, 3) under the torques ``tau`` (L, 3) applied from it, with the true noise
    levels ``process``, ``measurement`` (L,) in force: one F for each of ``lengths`` (the
    window's first so many samples, each at most L)."""
    length, nj = len(theta), arm.n
    F = np.zeros((nj, nj))
    found = {0: F.copy()}
    if length:
        D = np.asarray(arm.mass_matrix.map(length)(theta.T)).reshape(nj, length, nj)
        # b(k): columns j = −Te D⁻¹ ej τj, per sample (L, 3 joints, 3 losses).
        b = -Te * np.linalg.inv(D.transpose(1, 0, 2)) * tau[:, None, :]
        s = np.zeros((nj, 2, nj))  # per joint: [θ; ω] signature of each loss
        for k in range(length):
            propagate, S_inv = _ideal_filter(float(process[k]), float(measurement[k]), Te)
            if k:
                s = np.einsum("ab,jbl->jal", propagate, s)
            s[:, 1, :] += b[k]
            F = F + np.einsum("jal,ab,jbm->lm", s, S_inv, s)
            found[k + 1] = F
    return [0.5 * (found[n] + found[n].T) for n in lengths]


def isolated_information(F: np.ndarray, j: int) -> float:
    """1 / (F⁻¹)jj: what F says about loss j with the others unknown (the Schur complement; a
    loss whose actuator never pushed, a zero row, says nothing and is left out)."""
    others = [i for i in range(len(F)) if i != j and F[i, i] > 1e-12 * max(F.trace(), 1e-300)]
    if not others:
        return float(F[j, j])
    Foo = F[np.ix_(others, others)]
    Fjo = F[j, others]
    return float(max(0.0, F[j, j] - Fjo @ np.linalg.solve(Foo, Fjo)))


def fault_excitation(arm, t: np.ndarray, x: np.ndarray, tau: np.ndarray, process: np.ndarray,
                     measurement: np.ndarray, actuator: int, time: float, size: float,
                     windows: dict[str, float] = WINDOWS) -> dict[str, float]:
    """E of a jump of ``size`` of ``actuator`` (1-based) at ``time`` over each window (s after
    it), on a run's true states ``x``, applied torques ``tau`` and noise levels (each per
    sample of ``t``). A window that outlasts the run is cut at its end."""
    Te = float(t[1] - t[0])
    k0 = int(np.searchsorted(t, time - 1e-12))
    longest = max(windows.values())
    stop = min(len(t) - 1, k0 + int(round(longest / Te)))
    # The jump acts on the step from x(k0) to x(k0 + 1): measurements k0 + 1 .. k0 + L.
    theta, torque = x[k0:stop, :arm.n], tau[k0:stop]
    noise_q, noise_r = process[k0 + 1:stop + 1], measurement[k0 + 1:stop + 1]
    lengths = [min(stop - k0, int(round(seconds / Te))) for seconds in windows.values()]
    infos = information(arm, theta, torque, noise_q, noise_r, Te, lengths)
    return {name: size ** 2 * isolated_information(F, actuator - 1)
            for name, F in zip(windows, infos)}
