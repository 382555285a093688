"""Front/back consistency of many instance alignments: the joint flip labelling (exact Z2 synchronisation with
the anchor fixed) and the cycle-consistency checks of relative rotations used by the robust merge."""

from __future__ import annotations

import numpy as np

from meshpose.geometry.pose import geodesic_distance

__all__ = ["solve_flip_labels", "relative_rotation_cycle_errors", "inconsistent_triplets"]


def _best_labels_exhaustive(P: np.ndarray) -> np.ndarray:
    """Maximise Σ_{i<j} P[i, x_i, j, x_j] over x ∈ {0,1}^n with x_0 = 0, by enumeration. P: (n, 2, n, 2)."""
    n = P.shape[0]
    free = n - 1
    states = ((np.arange(2 ** free)[:, None] >> np.arange(free)[None, :]) & 1).astype(np.int64)
    states = np.concatenate([np.zeros((len(states), 1), np.int64), states], 1)      # (S, n), x_0 = 0
    onehot = np.eye(2)[states]                                                       # (S, n, 2)
    Q = P.copy()
    Q[np.arange(n), :, np.arange(n), :] = 0.0
    total = 0.5 * np.einsum("sia,iajb,sjb->s", onehot, Q, onehot)
    return states[int(np.argmax(total))]


def _best_labels_local(P: np.ndarray, x0: np.ndarray, max_sweeps: int = 50) -> np.ndarray:
    """Iterated conditional modes from x0 (x_0 stays 0): flip single labels while the objective improves."""
    n = P.shape[0]
    x = x0.copy()
    for _ in range(max_sweeps):
        changed = False
        for i in range(1, n):
            gain = [sum(P[i, a, j, x[j]] for j in range(n) if j != i) for a in (0, 1)]
            a = int(np.argmax(gain))
            if a != x[i] and gain[a] > gain[x[i]] + 1e-12:
                x[i], changed = a, True
        if not changed:
            break
    return x


def solve_flip_labels(P: np.ndarray, max_exhaustive: int = 14) -> np.ndarray:
    """Joint front/back labelling of the merged meshes (Z2 synchronisation with the anchor fixed).

    P: (n, 2, n, 2), P[i, a, j, b] = agreement (mean cosine) of mesh i in state a with mesh j in state b (state 0
    = current alignment, 1 = flipped); node 0 is the anchor, fixed to state 0. Exact by enumeration for up to
    ``max_exhaustive`` free meshes; beyond that, the sign of the leading eigenvector of the "same minus
    different" matrix (spectral Z2 synchronisation) polished by iterated conditional modes. Returns (n,) in {0,1}.
    """
    n = P.shape[0]
    if n - 1 <= max_exhaustive:
        return _best_labels_exhaustive(P)
    J = (P[:, 0, :, 0] + P[:, 1, :, 1]) - (P[:, 0, :, 1] + P[:, 1, :, 0])
    np.fill_diagonal(J, 0.0)
    vec = np.linalg.eigh(0.5 * (J + J.T))[1][:, -1]
    x = (np.sign(vec) != np.sign(vec[0] if vec[0] != 0 else 1.0)).astype(np.int64)
    return _best_labels_local(P, x)



def relative_rotation_cycle_errors(relative, valid=None) -> tuple[np.ndarray, np.ndarray]:
    """Cycle errors of pairwise relative rotations over all triplets.

    Args:
        relative: (Y, Y, 3, 3) with relative[i, j] = R_i_from_j (X_i = R·X_j).
        valid: (Y, Y) bool, which pairs were estimated (default all); a triplet needs (i,j), (i,k), (k,j).
    Returns:
        triplets: (T, 3) int (i, j, k) with i < j, k ∉ {i, j}; errors: (T,) radians,
        geodesic(R_ij, R_ik·R_kj).
    """
    relative = np.asarray(relative, np.float64)
    Y = relative.shape[0]
    valid = np.ones((Y, Y), bool) if valid is None else np.asarray(valid, bool)
    triplets, errors = [], []
    for i in range(Y):
        for j in range(i + 1, Y):
            for k in range(Y):
                if k in (i, j) or not (valid[i, j] and valid[i, k] and valid[k, j]):
                    continue
                triplets.append((i, j, k))
                errors.append(float(geodesic_distance(relative[i, j], relative[i, k] @ relative[k, j])))
    return np.asarray(triplets, int).reshape(-1, 3), np.asarray(errors)


def inconsistent_triplets(relative, tol_deg: float = 30.0, valid=None) -> list[tuple[int, int, int]]:
    """Triplets (i, j, k) whose cycle error geodesic(R_ij, R_ik·R_kj) exceeds ``tol_deg`` degrees."""
    triplets, errors = relative_rotation_cycle_errors(relative, valid)
    return [tuple(int(x) for x in t) for t, e in zip(triplets, errors, strict=True) if np.degrees(e) > tol_deg]
