"""Batched gradient refinement of rotations on the gather score (the fast search's last step); numpy, with a
:class:`~meshpose.inference.gather.GatherScorer` of either array library."""

from __future__ import annotations

import math

import numpy as np

from meshpose.inference.gather import GatherScorer, to_numpy

__all__ = ["exp_so3", "gradient_refine"]


def exp_so3(omega: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) → rotation matrices (..., 3, 3) (Rodrigues), numpy float64."""
    angle = np.linalg.norm(omega, axis=-1)[..., None, None]
    k = omega / np.maximum(angle[..., 0], 1e-12)
    zero = np.zeros(k.shape[:-1])
    Kx = np.stack([zero, -k[..., 2], k[..., 1], k[..., 2], zero, -k[..., 0], -k[..., 1], k[..., 0], zero],
                  -1).reshape(*k.shape[:-1], 3, 3)
    return np.eye(3) + np.sin(angle) * Kx + (1.0 - np.cos(angle)) * (Kx @ Kx)


def gradient_refine(scorer: GatherScorer, rotations, step_rad: float = math.radians(7.5), max_steps: int = 30,
                    tol_rad: float = math.radians(0.2), factors=(2.0, 1.0, 0.5, 0.25), merge_rad: float | None = None,
                    others=None, other_scores=None):
    """Batched gradient ascent with a line search on the gather score, for several starts at once.

    Each iteration tries, for every start still running, the rotations ``exp(α·ĝ)·R`` along its score gradient
    ĝ (a camera-frame rotation vector, :class:`GatherScorer`) for α = δ·``factors``: all starts and steps are
    scored in one batch, with their gradients. The best step is taken if it raises the score, and δ becomes
    that α; otherwise the start stays and δ shrinks below the smallest step tried. A start stops once
    δ < ``tol_rad``; the loop when all have stopped or after ``max_steps`` iterations.

    With ``merge_rad``, a start that comes within ``merge_rad`` of a better-scoring start, or of one of
    ``others`` (m, 3, 3) with ``other_scores`` (m,), is dropped: it is climbing a hill already being climbed.

    Returns:
        (rotations (n, 3, 3) float64, scores (n,) float64, iterations run, kept (n,) bool — False for dropped
        starts), numpy.
    """
    R = np.array(np.asarray(rotations, np.float64).reshape(-1, 3, 3))
    n = R.shape[0]
    sc, g = scorer(R, grad=True)
    best, grad = to_numpy(sc).astype(np.float64), to_numpy(g).astype(np.float64)
    delta = np.full(n, float(step_rad))
    alphas = np.asarray(factors, np.float64)
    kept = np.ones(n, bool)
    if merge_rad is not None:
        cos_merge = math.cos(merge_rad)
        fixed = np.zeros((0, 3, 3)) if others is None else np.asarray(others, np.float64).reshape(-1, 3, 3)
        fixed_scores = np.zeros(0) if others is None else np.asarray(other_scores, np.float64).reshape(-1)
    iterations = 0
    for _ in range(max_steps):
        run = np.flatnonzero(kept & (delta >= tol_rad))
        if len(run) == 0:
            break
        iterations += 1
        gr = grad[run]
        direction = gr / np.maximum(np.linalg.norm(gr, axis=-1, keepdims=True), 1e-12)
        step = delta[run, None] * alphas[None]                                     # (m, a)
        cand = exp_so3(step[..., None] * direction[:, None]) @ R[run][:, None]    # (m, a, 3, 3)
        sc, g = scorer(cand, grad=True)
        sc, g = to_numpy(sc).astype(np.float64), to_numpy(g).astype(np.float64)
        pick = sc.argmax(1)
        rows = np.arange(len(run))
        top = sc[rows, pick]
        moved = top > best[run]
        idx, pick, rows = run[moved], pick[moved], rows[moved]
        R[idx] = cand[rows, pick]
        best[idx] = top[moved]
        grad[idx] = g[rows, pick]
        delta[idx] = step[rows, pick]
        delta[run[~moved]] *= 0.5 * float(alphas.min())
        if merge_rad is not None and n + len(fixed) > 1:
            refs = np.concatenate([fixed, R])
            ref_scores = np.concatenate([fixed_scores, np.where(kept, best, -np.inf)])
            cos = (np.einsum("aij,bij->ab", R[run], refs) - 1.0) / 2.0               # (m, m_fixed + n)
            kept[run[((cos > cos_merge) & (ref_scores[None] > best[run][:, None])).any(1)]] = False
    return R, best, iterations, kept
