"""The exact set cover of Sec. III/IV-C of the paper: the fewest views whose P_v cover P_surf.

    minimize sum_v x_v   s.t.   sum_v A[v, i] x_v >= k_i for every coverable point i,  x in {0, 1}^M,
                                x_v = 1 for the forced views (the initial view),

solved by `scipy.optimize.milp` (HiGHS; the paper uses Gurobi), with k_i = min(k, number of views
that see p_i) for k-fold coverage. Points no candidate sees are reported as uncoverable. On a time-out
the incumbent is returned; without one (or when HiGHS fails) a greedy cover is, flagged as such.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp
from scipy.optimize import Bounds, LinearConstraint, milp


@dataclasses.dataclass(frozen=True, eq=False)
class CoverResult:
    """selected (K,) candidate indices (sorted); status: 'optimal', 'time_limit' (incumbent, maybe not
    optimal), 'greedy' (fallback) or 'empty'; coverable (N,) and covered (N,) masks; message."""

    selected: np.ndarray
    status: str
    coverable: np.ndarray
    covered: np.ndarray
    demand: np.ndarray  # (N,) k_i
    message: str

    @property
    def optimal(self) -> bool:
        return self.status == "optimal"


def greedy_cover(A: sp.csr_matrix, demand: np.ndarray, forced=()) -> np.ndarray:
    """Greedy k-fold cover: forced views first, then repeatedly the view meeting most residual demand."""
    A = sp.csr_matrix(A, dtype=np.int64)
    M = A.shape[0]
    chosen = np.zeros(M, bool)
    chosen[list(forced)] = True
    residual = np.asarray(demand, np.int64) - np.asarray(A[chosen].sum(axis=0)).ravel()
    while (residual > 0).any():
        gain = A @ (residual > 0).astype(np.int64)
        gain[chosen] = -1
        best = int(np.argmax(gain))
        if gain[best] <= 0:
            break
        chosen[best] = True
        residual -= A[best].toarray().ravel()
    return np.flatnonzero(chosen)


def set_cover(A, k: int = 1, forced=(), time_limit: float = 10.0) -> CoverResult:
    """Minimum k-fold cover of the coverable points by the rows of the visibility matrix A (M, N).

    forced: candidate indices that must be in the set (the current view). time_limit [s] for HiGHS.
    """
    A = sp.csr_matrix(A, dtype=bool)
    M, N = A.shape
    if k < 1:
        raise ValueError(f"set_cover: k (coverage multiplicity) must be >= 1, got {k}")
    forced = np.asarray(sorted(set(int(f) for f in forced)), int)
    if len(forced) and (forced.min() < 0 or forced.max() >= M):
        raise ValueError(f"set_cover: forced view indices {forced.tolist()} out of range for {M} candidates")
    if not time_limit > 0:
        raise ValueError(f"set_cover: time_limit must be > 0 s, got {time_limit}")
    count = np.asarray(A.sum(axis=0)).ravel()
    coverable = count > 0
    demand = np.minimum(count, k)
    notes = []
    if (~coverable).any():
        notes.append(f"{int((~coverable).sum())} of {N} points are seen by no candidate (uncoverable)")
    if k > 1 and (coverable & (count < k)).any():
        notes.append(
            f"{int((coverable & (count < k)).sum())} points are seen by fewer than k={k} candidates; "
            "their demand is clipped to their count"
        )
    if M == 0 or not coverable.any():
        sel = forced
        status = "empty"
        notes.append("nothing to cover" if M else "no candidates")
    else:
        cols = np.flatnonzero(coverable)
        lb_x = np.zeros(M)
        lb_x[forced] = 1.0
        res = milp(
            c=np.ones(M),
            constraints=LinearConstraint(A[:, cols].T.astype(np.float64), lb=demand[cols], ub=np.inf),
            integrality=np.ones(M),
            bounds=Bounds(lb_x, np.ones(M)),
            options={"time_limit": float(time_limit), "disp": False},
        )
        if res.status == 0 and res.x is not None:
            sel, status = np.flatnonzero(res.x > 0.5), "optimal"
        elif res.x is not None:
            sel, status = np.flatnonzero(res.x > 0.5), "time_limit"
            notes.append(f"HiGHS stopped ({res.message}); returning its incumbent, which may not be minimal")
        else:
            sel, status = greedy_cover(A, demand, forced), "greedy"
            notes.append(f"HiGHS gave no solution ({res.message}); greedy fallback, not minimal")
    hits = np.asarray(A[sel].sum(axis=0)).ravel() if len(sel) else np.zeros(N)
    covered = hits > 0
    return CoverResult(
        selected=np.asarray(sel, int),
        status=status,
        coverable=coverable,
        covered=covered,
        demand=demand,
        message="; ".join(notes) if notes else "optimal cover",
    )


__all__ = ["CoverResult", "greedy_cover", "set_cover"]
