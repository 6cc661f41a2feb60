"""Order of the views: the shortest open Hamiltonian path from the current view (Sec. IV-C).

Held-Karp's bitmask dynamic program is exact, vectorized with numpy layer by layer (all subsets of
one size at once): O(2^m m^2) time and O(2^m m) memory for m = n - 1 views after the start. Above
`exact_max` views a heuristic is used instead: nearest-neighbour starts improved by 2-opt and Or-opt
moves until no move helps (tests check it against Held-Karp). Edge costs avoid the object: the
shortest path around a sphere of radius rho about the centre (the baselines' rule: a straight
segment if it misses the sphere, else entry tangent + great-circle arc + exit tangent).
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
    "path_cost",
    "shortest_open_path",
    "sphere_avoiding_distances",
]
