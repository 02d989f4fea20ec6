"""geometry.skinning: top-k influences and LBS against their naive loops, and the normalisation round trip."""

import itertools

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.spatial.transform import Rotation

from hmc_usd.geometry.skinning import (
    influence_matrix,
    lbs,
    lbs_naive,
    top_k_influences,
    top_k_order,
    top_k_rows,
)
from hmc_usd.geometry.normalize import Normalization


def _random_rigid(rng, shape):
    m = np.broadcast_to(np.eye(4), shape + (4, 4)).copy()
    m[..., :3, :3] = Rotation.random(int(np.prod(shape)), random_state=rng).as_matrix().reshape(shape + (3, 3))
    m[..., :3, 3] = rng.normal(size=shape + (3,))
    return m


@pytest.mark.parametrize("v,p,t,sparse", list(itertools.product([1, 7, 50], [1, 3, 9], [1, 4], [False, True])))
def test_lbs_matches_naive(v, p, t, sparse):
    rng = np.random.default_rng(v * 100 + p * 10 + t)
    rest = rng.normal(size=(v, 3))
    w = rng.random((v, p)) * (rng.random((v, p)) > 0.4)
    w[:, 0] += 1e-3
    w /= w.sum(1, keepdims=True)
    m = _random_rigid(rng, (t, p))
    got = lbs(rest, sp.csr_matrix(w) if sparse else w, m)
    np.testing.assert_allclose(got, lbs_naive(rest, w, m), atol=1e-12)


def test_lbs_one_hot_is_rigid_motion():
    rng = np.random.default_rng(0)
    rest = rng.normal(size=(20, 3))
    m = _random_rigid(rng, (3,))
    w = np.zeros((20, 3))
    w[np.arange(20), np.arange(20) % 3] = 1.0
    got = lbs(rest, w, m)  # single frame form
    for i in range(20):
        j = i % 3
        np.testing.assert_allclose(got[i], m[j, :3, :3] @ rest[i] + m[j, :3, 3], atol=1e-12)


def test_lbs_rejects_bad_shapes():
    with pytest.raises(ValueError, match=r"weights must be \(V, P\)"):
        lbs(np.zeros((4, 3)), np.ones((4, 2)), np.broadcast_to(np.eye(4), (1, 3, 4, 4)))


def test_normalization_round_trip_and_transforms():
    rng = np.random.default_rng(1)
    v = rng.normal(size=(100, 3)) * [0.3, 1.8, 0.2] + [5, 1, -2]
    n = Normalization.fit(v)
    nv = n.apply(v)
    assert np.isclose(nv[:, 1].max() - nv[:, 1].min(), 1.0)
    np.testing.assert_allclose((nv.max(0) + nv.min(0)) / 2, 0, atol=1e-12)
    np.testing.assert_allclose(n.invert(nv), v, atol=1e-12)
    m = _random_rigid(rng, (2,))
    # A transform conjugated into normalised space acts the same way there.
    mn = n.apply_transforms(m)
    np.testing.assert_allclose(
        n.apply(lbs(v, np.ones((100, 1)), m[:1])), lbs(nv, np.ones((100, 1)), mn[:1]), atol=1e-10
    )
    np.testing.assert_allclose(n.invert_transforms(mn), m, atol=1e-12)


# --------------------------------------------------------------------------- top-k


def top_k_naive(w: np.ndarray, k: int):
    """Slow reference: per vertex, parts sorted by (-weight, index), the first k kept and renormalised."""
    order, kept = [], []
    for row in np.asarray(w, dtype=np.float64):
        parts = sorted(range(len(row)), key=lambda j: (-row[j], j))[: min(k, len(row))]
        order.append(parts)
        vals = [max(row[j], 0.0) for j in parts]
        total = sum(vals)
        kept.append([v / total for v in vals] if total > 0 else [1.0 / len(parts)] * len(parts))
    return np.array(order), np.array(kept)


def _weights(rng, v, p, zeros, ties):
    w = rng.random((v, p))
    if zeros:
        w *= rng.random((v, p)) > 0.5
        w[:, rng.integers(p)] += 0.1  # every row keeps some weight
    if ties:
        w = np.round(w * 4) / 4  # many equal weights per row
        w[w.sum(1) == 0, 0] = 1.0
    return w


@pytest.mark.parametrize("v,p,k,zeros,ties", list(itertools.product([1, 9, 40], [1, 3, 8, 13], [1, 4, 8],
                                                                     [False, True], [False, True])))
def test_top_k_matches_naive(v, p, k, zeros, ties):
    rng = np.random.default_rng(v * 1000 + p * 10 + k)
    w = _weights(rng, v, p, zeros, ties)
    order, kept = top_k_naive(w, k)
    np.testing.assert_array_equal(top_k_order(w, k), order)
    np.testing.assert_array_equal(top_k_order(sp.csr_matrix(w), k), order)

    idx, kept32, truncated = top_k_influences(w, k)
    np.testing.assert_array_equal(idx, np.where(kept > 0, order, 0))  # zero-weight slots hold index 0
    assert idx.dtype == np.int32 and kept32.dtype == np.float32
    np.testing.assert_allclose(kept32, kept, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(truncated, 1 - np.take_along_axis(w, order, 1).sum(1) / w.sum(1), atol=1e-12)

    rows = top_k_rows(w, k)
    dense = np.zeros_like(w)
    np.put_along_axis(dense, order, kept, axis=1)
    np.testing.assert_allclose(rows.toarray(), dense, atol=1e-15)
    np.testing.assert_allclose(influence_matrix(idx, kept32, p).toarray(), dense, atol=1e-7)


def test_top_k_rows_of_empty_and_negative_rows():
    w = np.array([[0.0, 0.0, 0.0], [-1.0, 0.5, 0.5], [0.2, 0.3, 0.5]])
    got = top_k_rows(w, 2).toarray()
    np.testing.assert_allclose(got, [[0.5, 0.5, 0.0], [0.0, 0.5, 0.5], [0.0, 0.375, 0.625]])


def test_top_k_influences_examples_and_errors():
    w = np.array([[0.1, 0.6, 0.3], [0.5, 0.0, 0.5]])
    idx, wk, truncated = top_k_influences(w, 2)
    assert idx.tolist() == [[1, 2], [0, 2]]  # ties: the lower part index first
    np.testing.assert_allclose(wk[0], [2 / 3, 1 / 3], rtol=1e-6)
    np.testing.assert_allclose(truncated, [0.1, 0.0], atol=1e-12)
    idx, wk, _ = top_k_influences(np.array([[0.0, 1.0, 0.0]]), 3)
    assert idx.tolist() == [[1, 0, 0]] and wk.tolist() == [[1.0, 0.0, 0.0]]
    with pytest.raises(ValueError, match="no positive"):
        top_k_influences(np.zeros((1, 3)), 2)
    with pytest.raises(ValueError, match="k must be"):
        top_k_order(np.ones((2, 3)), 0)
    with pytest.raises(ValueError, match=r"\(V, P\)"):
        top_k_order(np.ones(3), 2)
