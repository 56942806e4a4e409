"""The LP's stages: how the horizon is divided, and the matrices between steps and stages.

`ProblemSettings.stages` lays out the stages (`stage_lengths`); the build (`problem`)
sums per-step data into stages (`stage_sums`), releases a connection in the stage
holding its due step (`_release_matrix`) and carries a held release on to the next
stage (`_shift_matrix`).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp


def stage_lengths(horizon: int, fine_steps: int | None, coarse_step: int) -> tuple[int, ...]:
    """`fine_steps` stages of one step, then stages of `coarse_step` steps up to `horizon`.

    The last stage is shortened to end at the horizon. ``fine_steps=None`` (or
    >= horizon): every stage one step, the uniform grid.
    """
    if fine_steps is None or fine_steps >= horizon or coarse_step == 1:
        return (1,) * horizon
    rest = horizon - fine_steps
    tail = (rest % coarse_step,) if rest % coarse_step else ()
    return (1,) * fine_steps + (coarse_step,) * (rest // coarse_step) + tail


def stage_starts(stages) -> np.ndarray:
    """(K,) the step at which each stage starts."""
    return np.concatenate([[0], np.cumsum(stages)[:-1]]).astype(int)


def stage_sums(stages) -> sp.csr_matrix:
    """(K, H) sums per-step rows into per-stage rows."""
    H, K = int(sum(stages)), len(stages)
    return sp.csr_matrix((np.ones(H), (np.repeat(np.arange(K), stages), np.arange(H))), shape=(K, H))


def _release_matrix(stages, taus: np.ndarray) -> sp.csr_matrix:
    """(K*V, K*V): row (k, v) sums the connections (k', v) that are released in stage k.

    A connection in stage k' is released tau_v steps after the stage's start, in
    the stage holding that step (none if it is past the horizon). On one-step
    stages: row (k, v) picks (k - tau_v, v).
    """
    K, V = len(stages), len(taus)
    start = stage_starts(stages)
    stage_of_step = np.repeat(np.arange(K), stages)
    due_step = start[:, None] + taus[None, :]  # (K, V)
    ok = due_step < len(stage_of_step)
    src = np.arange(K)[:, None] * V + np.arange(V)[None, :]
    dst = np.where(ok, stage_of_step[np.minimum(due_step, len(stage_of_step) - 1)], 0) * V + np.arange(V)[None, :]
    return sp.csr_matrix((np.ones(int(ok.sum())), (dst[ok], src[ok])), shape=(K * V, K * V))


def _shift_matrix(H: int, taus: np.ndarray) -> sp.csr_matrix:
    """(H*V, H*V): row (k, v) picks (k - tau_v, v) in a row-major flattened (H, V) array."""
    V = len(taus)
    k = np.arange(H)[:, None]
    v = np.arange(V)[None, :]
    src_k = k - taus[None, :]
    ok = src_k >= 0
    rows = (k * V + v)[ok]
    cols = (src_k * V + v)[ok]
    return sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(H * V, H * V))
