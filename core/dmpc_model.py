"""Prediction matrices of the double-integrator model, paper eqs. (24)–(27).

State ``x = [d; v]`` (position [m; ENU], velocity [m/s; ENU]), input ``u`` = acceleration
[m/s²; ENU], step ``h_s`` [s]. Over a horizon of K steps, with ``U = [u_0; ...; u_{K-1}]`` (3K):

* positions  ``D = A0 @ x0 + Lam  @ U``  (3K), ``D[3k:3k+3]`` = position after k+1 inputs, eq. (27);
* velocities ``V = B0 @ x0 + LamV @ U``  (3K), same sampling (beyond the paper: velocity bounds).

Built once per configuration (:func:`build_prediction`); pure numpy, no solver.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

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
    a0, lam, b0, lam_v = _horizon(a_step, b_step, psi, phi, k_n)
    gamma = np.eye(3 * k_n) - np.eye(3 * k_n, k=-3)
    return PredictionMatrices(h_s, k_n, a_step, b_step, a0, lam, b0, lam_v, gamma)


def _horizon(a_step: np.ndarray, b_step: np.ndarray, pick_p: np.ndarray, pick_v: np.ndarray,
             k_n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A0, Λ (what ``pick_p`` picks after each of K steps of z⁺ = A z + B u: from z0 and from
    U) and B0, Λv (``pick_v``), eq. (27)."""
    a_pows = [np.eye(a_step.shape[0])]
    for _ in range(k_n):
        a_pows.append(a_step @ a_pows[-1])
    a0 = np.vstack([pick_p @ a_pows[k + 1] for k in range(k_n)])
    b0 = np.vstack([pick_v @ a_pows[k + 1] for k in range(k_n)])
    lam = np.zeros((3 * k_n, 3 * k_n))
    lam_v = np.zeros((3 * k_n, 3 * k_n))
    for row in range(k_n):
        for col in range(row + 1):
            blk = a_pows[row - col] @ b_step  # A^{row-col} B
            lam[3 * row : 3 * row + 3, 3 * col : 3 * col + 3] = pick_p @ blk
            lam_v[3 * row : 3 * row + 3, 3 * col : 3 * col + 3] = pick_v @ blk
    return a0, lam, b0, lam_v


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


# -- the closed loop of ArduCopter (core.autopilot) as a linear prediction model ------------------

#: closed-loop state ``z`` (21,): plan position d, plan velocity (the setpoints), the shaper's
#: desired position and velocity, the vehicle's position, velocity and delivered acceleration;
#: each a 3-vector [ENU]
Z_PLAN_POS, Z_PLAN_VEL, Z_DES_POS, Z_DES_VEL, Z_POS, Z_VEL, Z_ACC = (slice(3 * i, 3 * i + 3) for i in range(7))
Z_SIZE = 21


def closed_loop_system(model, accel_ff: bool) -> tuple[np.ndarray, np.ndarray]:  # noqa: ANN001
    """Continuous-time ``ż = A z + B u`` (u: the plan's acceleration [m/s²; ENU]) of a vehicle
    whose autopilot (``core.autopilot.AutopilotModel``, its unsaturated part: sqrt controllers
    linear, no acceleration or jerk bound) follows the plan's position+velocity setpoints (and
    its acceleration with ``accel_ff``)."""
    a = np.zeros((Z_SIZE, Z_SIZE))
    b = np.zeros((Z_SIZE, 3))
    for ax in range(3):
        g = model.horizontal if ax < 2 else model.vertical
        d, vp, dp, dv, p, v, ac = (3 * i + ax for i in range(7))
        kpa, kpv, kp, kv, lag = (g.shape_vel_gain_per_s, g.shape_pos_gain_per_s, g.pos_gain_per_s,
                                 g.vel_gain_per_s, g.lag_s)
        a[d, vp] = 1.0
        b[vp, ax] = 1.0
        a[dp, dv] = 1.0
        # shaper: s = kpa·(vp − dv) + kpa·kpv·(d − dp) (+ u)
        s_row = np.zeros(Z_SIZE)
        s_row[vp] += kpa
        s_row[dv] -= kpa
        s_row[d] += kpa * kpv
        s_row[dp] -= kpa * kpv
        s_u = 1.0 if accel_ff else 0.0
        a[dv] = s_row
        b[dv, ax] = s_u
        a[p, v] = 1.0
        a[v, ac] = 1.0
        # airframe: ȧ = (s + kv·(dv − v) + kv·kp·(dp − p) − a) / lag
        row = s_row.copy()
        row[dv] += kv
        row[v] -= kv
        row[dp] += kv * kp
        row[p] -= kv * kp
        row[ac] -= 1.0
        a[ac] = row / lag
        b[ac, ax] = s_u / lag
    return a, b


def discretise(a_c: np.ndarray, b_c: np.ndarray, tau_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation over ``tau_s`` [s]: z⁺ = Ad z + Bd u."""
    from scipy.linalg import expm

    n, m = b_c.shape
    blk = np.zeros((n + m, n + m))
    blk[:n, :n] = a_c
    blk[:n, n:] = b_c
    e = expm(blk * float(tau_s))
    return e[:n, :n], e[:n, n:]


@lru_cache(maxsize=64)
def _step_matrices(model, accel_ff: bool, h_s: float) -> tuple[np.ndarray, np.ndarray]:  # noqa: ANN001
    """Ad, Bd of one step ``h_s`` [s] of the closed loop (built once per model, shared read-only)."""
    ad, bd = discretise(*closed_loop_system(model, accel_ff), h_s)
    ad.setflags(write=False)
    bd.setflags(write=False)
    return ad, bd


def build_closed_loop_prediction(h_s: float, horizon_k: int, model, accel_ff: bool) -> PredictionMatrices:  # noqa: ANN001
    """The horizon matrices of the vehicle flying the plan: ``D = A0 z0 + Λ U`` are the
    *vehicle's* positions after each input (3K), ``V = B0 z0 + Λv U`` its velocities, z0 the
    closed-loop state (21,); Γ as for the double integrator. ``a_step``, ``b_step``: one step."""
    k_n = int(horizon_k)
    ad, bd = _step_matrices(model, bool(accel_ff), float(h_s))
    pick_p = np.zeros((3, Z_SIZE))
    pick_p[:, Z_POS] = np.eye(3)
    pick_v = np.zeros((3, Z_SIZE))
    pick_v[:, Z_VEL] = np.eye(3)
    a0, lam, b0, lam_v = _horizon(ad, bd, pick_p, pick_v, k_n)
    gamma = np.eye(3 * k_n) - np.eye(3 * k_n, k=-3)
    return PredictionMatrices(h_s, k_n, ad, bd, a0, lam, b0, lam_v, gamma)


def closed_loop_run(model, accel_ff: bool, z0: np.ndarray, accel_enu_mps2: np.ndarray, h_s: float,  # noqa: ANN001
                    tau_s: float) -> np.ndarray:
    """The closed-loop state (21,) ``tau_s`` [s] after ``z0``, the plan's inputs ``(K, 3)``
    [m/s²] piecewise constant over steps of ``h_s`` (past the last: the last)."""
    z = np.asarray(z0, float).copy()
    acc = np.asarray(accel_enu_mps2, float).reshape(-1, 3)
    whole = int(max(0.0, tau_s) // h_s)
    rest = max(0.0, tau_s) - whole * h_s
    if whole:
        ad, bd = _step_matrices(model, bool(accel_ff), float(h_s))
        for k in range(whole):
            z = ad @ z + bd @ acc[min(k, len(acc) - 1)]
    if rest > 1e-9:
        ad, bd = discretise(*closed_loop_system(model, accel_ff), rest)
        z = ad @ z + bd @ acc[min(whole, len(acc) - 1)]
    return z
