"""Prediction matrices of the double-integrator model, paper eqs. (24)–(27).

State ``x = [d; v]`` (position [m; ENU], velocity [m/s; ENU]), input ``u`` = acceleration
[m/s²; ENU], step ``h_s`` [s]. Over a horizon of K steps, with ``U = [u_0; ...; u_{K-1}]`` (3K):

* positions  ``D = A0 @ x0 + Lam  @ U``  (3K), ``D[3k:3k+3]`` = position after k+1 inputs, eq. (27);
* velocities ``V = B0 @ x0 + LamV @ U``  (3K), same sampling (beyond the paper: velocity bounds).

Built once per configuration (:func:`build_prediction`); pure numpy, no solver.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PredictionMatrices:
    """Horizon matrices of eq. (27) for step ``h_s`` [s] and horizon ``horizon_k`` steps."""

    h_s: float
    horizon_k: int
    a_step: np.ndarray  # (6, 6) eq. (25) A
    b_step: np.ndarray  # (6, 3) eq. (25) B
    a0: np.ndarray  # (3K, 6) position from initial state, eq. (27) A0
    lam: np.ndarray  # (3K, 3K) position from inputs, eq. (27) Λ
    b0: np.ndarray  # (3K, 6) velocity from initial state
    lam_v: np.ndarray  # (3K, 3K) velocity from inputs
    gamma: np.ndarray  # (3K, 3K) input-difference operator Γ of eq. (32)


def build_prediction(h_s: float, horizon_k: int) -> PredictionMatrices:
    """Build A, B (eq. 25), A0, Λ (eq. 27), their velocity counterparts and Γ (eq. 32)."""
    k_n = int(horizon_k)
    eye3 = np.eye(3)
    a_step = np.block([[eye3, h_s * eye3], [np.zeros((3, 3)), eye3]])
    b_step = np.vstack([(h_s**2 / 2.0) * eye3, h_s * eye3])
    psi = np.hstack([eye3, np.zeros((3, 3))])  # Ψ = [I 0] picks the position
    phi = np.hstack([np.zeros((3, 3)), eye3])  # picks the velocity
    a_pows = [np.eye(6)]
    for _ in range(k_n):
        a_pows.append(a_step @ a_pows[-1])
    a0 = np.vstack([psi @ a_pows[k + 1] for k in range(k_n)])
    b0 = np.vstack([phi @ a_pows[k + 1] for k in range(k_n)])
    lam = np.zeros((3 * k_n, 3 * k_n))
    lam_v = np.zeros((3 * k_n, 3 * k_n))
    for row in range(k_n):
        for col in range(row + 1):
            blk = a_pows[row - col] @ b_step  # A^{row-col} B
            lam[3 * row : 3 * row + 3, 3 * col : 3 * col + 3] = psi @ blk
            lam_v[3 * row : 3 * row + 3, 3 * col : 3 * col + 3] = phi @ blk
    gamma = np.eye(3 * k_n) - np.eye(3 * k_n, k=-3)
    return PredictionMatrices(h_s, k_n, a_step, b_step, a0, lam, b0, lam_v, gamma)


def rollout(
    h_s: float, pos_enu_m: np.ndarray, vel_enu_mps: np.ndarray, accel_enu_mps2: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Step eq. (24) directly with accelerations ``(K, 3)``; return positions and velocities ``(K, 3)``
    after each input (the reference the matrix form is tested against)."""
    d = np.asarray(pos_enu_m, dtype=float).copy()
    v = np.asarray(vel_enu_mps, dtype=float).copy()
    acc = np.asarray(accel_enu_mps2, dtype=float)
    out_d = np.empty_like(acc)
    out_v = np.empty_like(acc)
    for k, a in enumerate(acc):
        d = d + h_s * v + 0.5 * h_s**2 * a
        v = v + h_s * a
        out_d[k] = d
        out_v[k] = v
    return out_d, out_v
