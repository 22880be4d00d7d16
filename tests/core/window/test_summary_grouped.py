"""The grouped dot summaries: the same cost as one ``summary_rows`` per group."""

from __future__ import annotations

import numpy as np
import pytest

from wsr_gtsam.core.window import factors as wf


def _groups(rng: np.random.Generator, sizes: list[int], n_lat: int) -> tuple:
    n = sum(sizes)
    off = rng.normal(size=(n, 2))
    info = rng.uniform(0.0, 1e5, n)
    lat = rng.normal(size=(n, n_lat)) if n_lat else None
    starts = np.r_[0, np.cumsum(sizes)]
    return off, info, lat, starts


def test_grouped_rows_give_each_groups_moment_matrix() -> None:
    rng = np.random.default_rng(5)
    sizes = [1, 2, 11, 12, 40, 3, 200, 13, 7]
    off, info, lat, starts = _groups(rng, sizes, 8)
    # a group whose lateral columns repeat the constant one: a rank-deficient moment matrix
    g = slice(starts[6], starts[7])
    lat[g, 0] = 0.3
    lat[g, 1] = lat[g, 2]
    got = wf.summary_rows_grouped(off, info, lat, starts)
    assert len(got) == len(sizes)
    for i in range(len(sizes)):
        s = slice(starts[i], starts[i + 1])
        ref = wf.summary_rows(off[s], info[s], lat[s])
        assert got[i].shape == ref.shape
        M, M_ref = got[i].T @ got[i], ref.T @ ref
        assert np.max(np.abs(M - M_ref)) <= 1e-12 * np.max(np.abs(M_ref))


def test_grouped_rows_chunked_and_without_lateral_columns(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(6)
    sizes = [*rng.integers(1, 30, 60).tolist(), 80, 5]  # the 80: a group beyond one chunk
    off, info, _, starts = _groups(rng, sizes, 0)
    whole = wf.summary_rows_grouped(off, info, None, starts)
    monkeypatch.setattr(wf, "_GROUPED_CHUNK_ROWS", 50)  # several groups per chunk, and one
    chunked = wf.summary_rows_grouped(off, info, None, starts)
    for i in range(len(sizes)):
        s = slice(starts[i], starts[i + 1])
        ref = wf.summary_rows(off[s], info[s])
        for rows in (whole[i], chunked[i]):
            z = rng.normal(size=3)
            assert abs(np.sum((rows @ z) ** 2) - np.sum((ref @ z) ** 2)) <= 1e-9 * np.sum(
                (ref @ z) ** 2
            )


def test_psd_factor_of_singular_matrices() -> None:
    rng = np.random.default_rng(7)
    X = rng.normal(size=(50, 20, 6))
    X[:, :, 4] = 0.5 * X[:, :, 0] - X[:, :, 1]  # rank 5
    X[:10] *= 1e-3  # scales differ between matrices
    M = np.einsum("gni,gnj->gij", X, X)
    R = wf._psd_factor(M)
    err = np.abs(np.swapaxes(R, 1, 2) @ R - M).max(axis=(1, 2))
    assert np.all(err <= 1e-12 * np.abs(M).max(axis=(1, 2)))
