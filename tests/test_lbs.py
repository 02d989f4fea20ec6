"""geometry.lbs against its naive loop, and the normalisation round trip."""

import itertools

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.spatial.transform import Rotation

from hmc_usd.geometry.lbs import lbs, lbs_naive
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
