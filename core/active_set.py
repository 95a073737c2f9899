"""Exact QP solution on a guessed active set, certified by its KKT conditions.

A DMPC step's QP changes little from one step to the next, and so does the set of its
constraints that hold with equality at the optimum. Given that set, the optimum of

    min ½xᵀPx + cᵀx   s.t.   lo ≤ Cx ≤ hi,   C = [G; I]   (the box x_l ≤ x ≤ x_u as rows of I)

solves one linear system (P positive definite, the equality rows Cₐ):

    ν = (Cₐ P⁻¹ Cₐᵀ)⁻¹ (Cₐ x₀ − bₐ),   x = x₀ − P⁻¹Cₐᵀν,   x₀ = −P⁻¹c.

x is the QP's unique optimum exactly when the Karush–Kuhn–Tucker conditions hold: stationarity
(Px + c + Cₐᵀν = 0, true by construction), the active rows at their bounds, every other row
inside its bounds, and each active row's multiplier of the sign of its side (ν ≤ 0 at a lower
bound, ν ≥ 0 at an upper one). All are checked; when they hold, the point is the optimum (to
floating point), which the interior-point solver reaches only to its tolerance. When they do
not, a few primal–dual fix-ups are tried (violated rows join the set, rows of the wrong sign
leave it); if none is certified the caller solves the QP with PIQP, as without a guess.

Pure numpy, no I/O. Units are whatever the QP's are.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["ActiveSetSolution", "prepare", "solve_on_active_set"]

#: feasibility tolerance of a row, relative to (1 + |bound|)
FEAS_TOL = 1e-8
#: an active row's multiplier may be this far (relative to the largest) on the wrong side
DUAL_TOL = 1e-9
#: |Cₐx − bₐ| accepted on the active rows (a near-singular system fails this)
RESID_TOL = 1e-7


@dataclass(frozen=True)
class ActiveSetSolution:
    """The certified optimum ``x`` and its active set (``at_lo``, ``at_hi``: bool over the rows
    of C = [G; I]), with the number of fix-ups it took from the guess."""

    x: np.ndarray
    at_lo: np.ndarray
    at_hi: np.ndarray
    fixups: int


def _dposv() -> Any:
    """LAPACK's Cholesky solve (scipy), imported on first use, not with this module: every gcs
    command imports core, and the import takes ~0.15 s (a planner calls this when it is made,
    so that its first step does not pay it)."""
    global _DPOSV
    if _DPOSV is None:
        from scipy.linalg import lapack

        _DPOSV = lapack.dposv
    return _DPOSV


_DPOSV: Any = None


def prepare() -> None:
    """Import what :func:`solve_on_active_set` needs now (~0.15 s once per process), not in a
    timed step."""
    _dposv()


def solve_on_active_set(
    p_inv: np.ndarray,
    c: np.ndarray,
    rows: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    guess_lo: np.ndarray,
    guess_hi: np.ndarray,
    max_fixups: int = 3,
) -> ActiveSetSolution | None:
    """The optimum of ½xᵀPx + cᵀx s.t. lo ≤ Cx ≤ hi, from the active set guessed by
    ``guess_lo``/``guess_hi`` (bool over the rows of C), or None when no set within
    ``max_fixups`` fix-ups of the guess is certified optimal (or its system is singular).
    ``rows`` is C = [G; I] (m + n, n): the QP's rows, then one unit row per variable (its box);
    ``p_inv`` is P⁻¹ (n, n), P positive definite; ``lo``/``hi`` are (m + n,), ±1e30 for no bound."""
    dposv = _dposv()
    at_lo = guess_lo.copy()
    at_hi = guess_hi & ~at_lo
    x0 = -(p_inv @ c)
    tol_lo = lo - FEAS_TOL * (1.0 + np.abs(lo))
    tol_hi = hi + FEAS_TOL * (1.0 + np.abs(hi))
    for fix in range(max_fixups + 1):
        act = at_lo | at_hi
        ia = np.flatnonzero(act)
        if ia.size:
            ca = rows.take(ia, axis=0)  # (rows[ia]; take is a third of its cost)
            side_lo = at_lo.take(ia)
            b = np.where(side_lo, lo.take(ia), hi.take(ia))
            v = p_inv @ ca.T
            _, nu, info = dposv(ca @ v, ca @ x0 - b)  # S = Cₐ P⁻¹ Cₐᵀ: positive definite unless the rows are dependent
            if info != 0:
                return None
            x = x0 - v @ nu
            wrong = np.where(side_lo, -nu, nu) < -DUAL_TOL * (1.0 + float(np.abs(nu).max()))
        else:
            b = nu = np.zeros(0)
            x = x0
            wrong = np.zeros(0, bool)
        cx = rows @ x
        free = ~act
        out_lo = (cx < tol_lo) & free
        out_hi = (cx > tol_hi) & free
        if not (out_lo.any() or out_hi.any() or wrong.any()):
            if ia.size and float(np.abs(cx.take(ia) - b).max()) > RESID_TOL * (1.0 + float(np.abs(b).max())):
                return None
            if not np.isfinite(x).all():
                return None
            return ActiveSetSolution(x, at_lo, at_hi, fix)
        if fix == max_fixups:
            break
        drop = ia[wrong]
        at_lo[drop] = False
        at_hi[drop] = False
        at_lo |= out_lo
        at_hi |= out_hi & ~out_lo
    return None
