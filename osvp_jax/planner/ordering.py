"""Order of the views: the shortest open Hamiltonian path from the current view (Sec. IV-C).

Held-Karp's bitmask dynamic program is exact, vectorized with numpy layer by layer (all subsets of
one size at once): O(2^m m^2) time and O(2^m m) memory for m = n - 1 views after the start. Above
`exact_max` views a heuristic is used instead: nearest-neighbour starts improved by 2-opt and Or-opt
moves until no move helps (tests check it against Held-Karp). Edge costs avoid the object: the
shortest path around a sphere of radius rho about the centre (the baselines' rule: a straight
segment if it misses the sphere, else entry tangent + great-circle arc + exit tangent).

`joint_aware_path` orders views and picks one of each view's IK solutions together (a generalized
TSP over (view, solution) pairs): the edge cost adds the joint-space distance between the two
solutions to the Cartesian one, so that consecutive views are joined within one IK branch where one
exists. Exact (Held-Karp over subsets x last view x its solution) up to `exact_max` views; above it,
the Cartesian heuristic order with the solutions chosen by dynamic programming along it.
"""

from __future__ import annotations

import numpy as np

EXACT_MAX = 16  # Held-Karp up to this many views (0.5 s on a 2-core CPU; see benchmarks/README.md)


def sphere_avoiding_distances(p_world: np.ndarray, center: np.ndarray, radius: float) -> np.ndarray:
    """Length [m] of the shortest path between every pair of points (n, 3) that stays outside the
    sphere (center, radius): |a - b| if the segment misses it, else
    sqrt(|a|^2 - rho^2) + sqrt(|b|^2 - rho^2) + rho (theta - acos(rho/|a|) - acos(rho/|b|)),
    a, b relative to the centre, theta their angle. Points inside the sphere shrink rho to their
    distance for their pairs. (n, n), symmetric, zero diagonal."""
    rel = np.asarray(p_world, np.float64) - np.asarray(center, np.float64)
    r = np.linalg.norm(rel, axis=1)
    straight = np.linalg.norm(rel[:, None] - rel[None], axis=-1)
    rho = np.minimum(radius, np.minimum(r[:, None], r[None]))
    ra, rb = r[:, None], r[None]
    rs = np.maximum(r, 1e-12)
    cos_t = np.clip((rel @ rel.T) / (rs[:, None] * rs[None]), -1.0, 1.0)
    theta = np.arccos(cos_t)
    with np.errstate(invalid="ignore", divide="ignore"):
        alpha = np.arccos(np.clip(rho / np.maximum(ra, 1e-12), -1, 1))
        beta = np.arccos(np.clip(rho / np.maximum(rb, 1e-12), -1, 1))
        around = np.sqrt(np.maximum(ra**2 - rho**2, 0)) + np.sqrt(np.maximum(rb**2 - rho**2, 0))
        around = around + rho * (theta - alpha - beta)
    D = np.where((theta > alpha + beta) & (rho > 0), around, straight)
    np.fill_diagonal(D, 0.0)
    return D


def path_cost(D: np.ndarray, order) -> float:
    """Length of the open path visiting `order`."""
    order = np.asarray(order)
    return float(D[order[:-1], order[1:]].sum())


def held_karp(D: np.ndarray, start: int = 0) -> tuple[np.ndarray, float]:
    """Exact shortest open Hamiltonian path from `start` over all nodes of D (n, n); (order, cost)."""
    D = _check_matrix(D, start)
    n = len(D)
    if n <= 2:
        order = np.array([start] + [i for i in range(n) if i != start])
        return order, path_cost(D, order)
    others = np.array([i for i in range(n) if i != start])
    m = n - 1
    Do = D[np.ix_(others, others)]
    full = 1 << m
    dp = np.full((full, m), np.inf)
    parent = np.full((full, m), -1, dtype=np.int16)
    bits = 1 << np.arange(m)
    dp[bits, np.arange(m)] = D[start, others]
    masks = np.arange(full)
    popcount = np.zeros(full, np.int64)
    for b in range(m):
        popcount += (masks >> b) & 1
    for size in range(2, m + 1):
        layer = masks[popcount == size]
        for j in range(m):
            sel = layer[(layer >> j) & 1 == 1]
            prev = sel ^ (1 << j)
            cand = dp[prev] + Do[:, j][None]  # (len, m); inf where i is not in prev
            best = np.argmin(cand, axis=1)
            dp[sel, j] = cand[np.arange(len(sel)), best]
            parent[sel, j] = best
    last = int(np.argmin(dp[full - 1]))
    cost = float(dp[full - 1, last])
    path, mask = [], full - 1
    while last >= 0:
        path.append(last)
        prev_last = int(parent[mask, last])
        mask ^= 1 << last
        last = prev_last
    order = np.array([start] + [int(others[i]) for i in reversed(path)])
    return order, cost


def _two_opt(D, order):
    n = len(order)
    improved = True
    while improved:
        improved = False
        for i in range(1, n - 1):
            a = order[i - 1]
            for j in range(i + 1, n):
                b, c = order[i], order[j]
                d_next = D[c, order[j + 1]] if j + 1 < n else 0.0
                new_next = D[b, order[j + 1]] if j + 1 < n else 0.0
                delta = D[a, c] + new_next - D[a, b] - d_next
                if delta < -1e-12:
                    order[i : j + 1] = order[i : j + 1][::-1]
                    improved = True
    return order


def _or_opt(D, order):
    improved = False
    n = len(order)
    for seg_len in (1, 2, 3):
        for i in range(1, n - seg_len + 1):
            seg = order[i : i + seg_len]
            rest = np.concatenate([order[:i], order[i + seg_len :]])
            base = path_cost(D, order)
            best, best_cost = None, base - 1e-12
            for pos in range(1, len(rest) + 1):
                for s in (seg, seg[::-1]):
                    cand = np.concatenate([rest[:pos], s, rest[pos:]])
                    c = path_cost(D, cand)
                    if c < best_cost:
                        best, best_cost = cand, c
            if best is not None:
                return best, True
    return order, improved


def heuristic_path(D: np.ndarray, start: int = 0, n_restarts: int = 8, seed: int = 0) -> tuple[np.ndarray, float]:
    """Open path from `start`: nearest-neighbour and random starts, each improved by 2-opt and
    Or-opt (segments of 1-3, either direction) to a local optimum; the best (order, cost)."""
    D = _check_matrix(D, start)
    n = len(D)
    rng = np.random.default_rng(seed)
    others = np.array([i for i in range(n) if i != start])
    inits = []
    nn, left = [start], set(others.tolist())
    while left:
        nxt = min(left, key=lambda j: D[nn[-1], j])
        nn.append(nxt)
        left.remove(nxt)
    inits.append(np.array(nn))
    for _ in range(max(0, n_restarts - 1)):
        inits.append(np.concatenate([[start], rng.permutation(others)]))
    best, best_cost = None, np.inf
    for order in inits:
        order = order.copy()
        while True:
            order = _two_opt(D, order)
            order, moved = _or_opt(D, order)
            if not moved:
                break
        c = path_cost(D, order)
        if c < best_cost:
            best, best_cost = order, c
    return best, best_cost


def shortest_open_path(D: np.ndarray, start: int = 0, exact_max: int = EXACT_MAX) -> tuple[np.ndarray, float, bool]:
    """Held-Karp for n <= exact_max nodes, else the heuristic; (order, cost, exact)."""
    if len(D) <= exact_max:
        return (*held_karp(D, start), True)
    return (*heuristic_path(D, start), False)


def solution_distances(Q: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Joint-space distance [rad] (Euclidean) between every pair of IK solutions: Q (n, S, d)
    solutions of n views, valid (n, S) bool; (n, S, n, S), inf where either solution is invalid."""
    Q = np.asarray(Q, np.float64)
    d = np.linalg.norm(Q[:, :, None, None, :] - Q[None, None, :, :, :], axis=-1)
    ok = np.asarray(valid, bool)
    return np.where(ok[:, :, None, None] & ok[None, None], d, np.inf)


def _chain_solutions(C: np.ndarray, order: np.ndarray) -> tuple[np.ndarray, float]:
    """For a fixed view order, the solution per view minimizing the summed edge costs C (n, S, n, S)
    (Viterbi); the first view's solution is 0. Returns (solution (n,), cost)."""
    S = C.shape[1]
    cost = np.full(S, np.inf)
    cost[0] = 0.0
    back = []
    for a, b in zip(order[:-1], order[1:]):
        total = cost[:, None] + C[a, :, b, :]
        back.append(np.argmin(total, axis=0))
        cost = total[back[-1], np.arange(S)]
    sol = np.zeros(len(order), int)
    sol[-1] = int(np.argmin(cost))
    for k in range(len(order) - 1, 0, -1):
        sol[k - 1] = back[k - 1][sol[k]]
    return sol, float(cost.min())


def joint_aware_path(
    D: np.ndarray, Q: np.ndarray, valid: np.ndarray, joint_weight: float, start: int = 0, exact_max: int = EXACT_MAX
) -> tuple[np.ndarray, np.ndarray, float, bool]:
    """Open path from view `start` (its solution 0 fixed: where the robot is) over all n views,
    choosing per view one of its IK solutions Q (n, S, d) [rad] (valid (n, S); each view needs one),
    minimizing sum D[i, j] + joint_weight * ||q_ia - q_jb|| over consecutive pairs (D [m], joint_weight
    [m/rad]). Returns (order (n,), solution (n,) per position of the order, cost, exact)."""
    D = _check_matrix(D, start)
    valid = np.asarray(valid, bool)
    n, S = valid.shape
    if Q.shape[:2] != (n, S):
        raise ValueError(f"Q must be (n={n}, S={S}, d), got {Q.shape}")
    return generalized_path(D[:, None, :, None] + joint_weight * solution_distances(Q, valid), start, exact_max)


def generalized_path(C: np.ndarray, start: int = 0, exact_max: int = EXACT_MAX):
    """The generalized TSP of `joint_aware_path` for any edge costs C (n, S, n, S) between (view,
    solution) pairs (inf: no edge); the start view's solution 0 is fixed and every other view is
    visited once in one of its solutions. Exact Held-Karp over (subset, last view, its solution) up
    to exact_max views, else the heuristic order on each view pair's cheapest edge with the
    solutions chosen along it. Returns (order (n,), solution (n,), cost, exact)."""
    C = np.asarray(C, np.float64).copy()
    n, S = C.shape[:2]
    if C.shape != (n, S, n, S) or not 0 <= start < n:
        raise ValueError(f"C must be (n, S, n, S) with 0 <= start < n, got {C.shape}, start {start}")
    C[start, 1:] = np.inf
    C[:, :, start, 1:] = np.inf
    if n == 1:
        return np.array([start]), np.zeros(1, int), 0.0, True
    if n > exact_max:  # the heuristic on the cheapest edge per view pair, then the solutions along its order
        best = C.min(axis=(1, 3))
        order, _ = heuristic_path(np.where(np.isfinite(best), best, 1e6), start)
        sol, cost = _chain_solutions(C, order)
        return order, sol, cost, False
    others = np.array([i for i in range(n) if i != start])
    m = n - 1
    Co = C[np.ix_(others, np.arange(S), others, np.arange(S))]  # (m, S, m, S)
    full = 1 << m
    dp = np.full((full, m, S), np.inf)
    parent = np.full((full, m, S, 2), -1, dtype=np.int16)
    bits = 1 << np.arange(m)
    dp[bits, np.arange(m)] = C[start, 0][others]
    masks = np.arange(full)
    popcount = np.zeros(full, np.int64)
    for b in range(m):
        popcount += (masks >> b) & 1
    flat = Co.reshape(m * S, m, S)
    for size in range(2, m + 1):
        layer = masks[popcount == size]
        for j in range(m):
            sel = layer[(layer >> j) & 1 == 1]
            prev = sel ^ (1 << j)
            cand = dp[prev].reshape(len(sel), m * S, 1) + flat[:, j, :][None]  # (len, m S, S)
            best = np.argmin(cand, axis=1)  # (len, S)
            dp[sel, j] = np.take_along_axis(cand, best[:, None, :], axis=1)[:, 0]
            parent[sel, j, :, 0], parent[sel, j, :, 1] = best // S, best % S
    last, last_s = np.unravel_index(int(np.argmin(dp[full - 1])), (m, S))
    cost = float(dp[full - 1, last, last_s])
    if not np.isfinite(cost):
        raise ValueError("no sequence of (view, IK solution) pairs joins the views")
    path, mask = [], full - 1
    while last >= 0:
        path.append((int(last), int(last_s)))
        p_last, p_s = parent[mask, last, last_s]
        mask ^= 1 << int(last)
        last, last_s = int(p_last), int(p_s)
    path.reverse()
    order = np.array([start] + [int(others[i]) for i, _ in path])
    sol = np.array([0] + [s for _, s in path])
    return order, sol, cost, True


def _check_matrix(D, start):
    D = np.asarray(D, np.float64)
    if D.ndim != 2 or D.shape[0] != D.shape[1] or len(D) == 0:
        raise ValueError(f"the distance matrix must be square and non-empty, got shape {D.shape}")
    if not np.isfinite(D).all():
        raise ValueError("the distance matrix must be finite")
    if not 0 <= start < len(D):
        raise ValueError(f"start {start} out of range for {len(D)} nodes")
    return D


__all__ = [
    "EXACT_MAX",
    "held_karp",
    "heuristic_path",
    "generalized_path",
    "joint_aware_path",
    "path_cost",
    "shortest_open_path",
    "solution_distances",
    "sphere_avoiding_distances",
]
