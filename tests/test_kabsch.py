"""Weighted Kabsch against known transforms and a per-entry loop reference."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hmc_usd.geometry.kabsch import kabsch_naive, rigid_to_matrix, rotation_from_covariance, weighted_kabsch


def _random_rigid(rng, batch):
    r = Rotation.random(int(np.prod(batch)), random_state=rng).as_matrix().reshape(batch + (3, 3))
    t = rng.normal(size=batch + (3,))
    return r, t


def _apply(r, t, x):
    return np.einsum("...ab,...nb->...na", r, x) + t[..., None, :]


def test_recovers_exact_rigid_transforms_batched():
    rng = np.random.default_rng(0)
    batch = (5, 7)
    src = rng.normal(size=batch + (20, 3))
    r, t = _random_rigid(rng, batch)
    w = rng.uniform(0.1, 2.0, size=batch + (20,))
    r_fit, t_fit = weighted_kabsch(src, _apply(r, t, src), w)
    assert r_fit.shape == batch + (3, 3) and t_fit.shape == batch + (3,)
    np.testing.assert_allclose(r_fit, r, atol=1e-10)
    np.testing.assert_allclose(t_fit, t, atol=1e-10)


def test_noisy_is_close_and_weights_matter():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(200, 3))
    r, t = _random_rigid(rng, ())
    dst = _apply(r, t, src) + rng.normal(scale=1e-3, size=src.shape)
    r_fit, t_fit = weighted_kabsch(src, dst)
    assert np.abs(r_fit - r).max() < 1e-3
    assert np.abs(t_fit - t).max() < 1e-3
    # Corrupt half the points; zero weight on them must still give the clean answer.
    bad = dst.copy()
    bad[100:] += rng.normal(size=(100, 3))
    w = np.r_[np.ones(100), np.zeros(100)]
    r_w, _ = weighted_kabsch(src, bad, w)
    r_u, _ = weighted_kabsch(src, bad)
    assert np.abs(r_w - r).max() < 1e-3
    assert np.abs(r_u - r).max() > 1e-2


def test_never_a_reflection_for_mirrored_inputs():
    rng = np.random.default_rng(2)
    src = rng.normal(size=(50, 10, 3))
    mirror = np.diag([-1.0, 1.0, 1.0])
    dst = src @ mirror.T
    r_fit, _ = weighted_kabsch(src, dst)
    np.testing.assert_allclose(np.linalg.det(r_fit), 1.0, atol=1e-10)
    np.testing.assert_allclose(r_fit @ np.swapaxes(r_fit, -1, -2), np.broadcast_to(np.eye(3), r_fit.shape), atol=1e-10)
    # Planar (rank-2) mirrored input: the reflection fix must pick the proper rotation.
    flat = src.copy()
    flat[..., 2] = 0.0
    r_flat, _ = weighted_kabsch(flat, flat @ mirror.T)
    np.testing.assert_allclose(np.linalg.det(r_flat), 1.0, atol=1e-10)


def test_matches_naive_reference():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(4, 3, 12, 3))
    dst = rng.normal(size=(4, 3, 12, 3))  # unrelated: a generic least-squares problem
    w = rng.uniform(0.0, 1.0, size=(4, 3, 12))
    w[0, 0] = 0.0  # all-zero weights → identity
    r_fit, t_fit = weighted_kabsch(src, dst, w)
    r_ref, t_ref = kabsch_naive(src, dst, w)
    np.testing.assert_allclose(r_fit, r_ref, atol=1e-9)
    np.testing.assert_allclose(t_fit, t_ref, atol=1e-9)
    np.testing.assert_allclose(r_fit[0, 0], np.eye(3))
    np.testing.assert_allclose(t_fit[0, 0], 0.0)


def test_optimal_against_perturbations():
    # Independent check of optimality: no nearby rotation has lower weighted error.
    rng = np.random.default_rng(4)
    src, dst, w = rng.normal(size=(30, 3)), rng.normal(size=(30, 3)), rng.uniform(size=30)
    r, t = weighted_kabsch(src, dst, w)

    def cost(rr, tt):
        return float((w * ((src @ rr.T + tt - dst) ** 2).sum(1)).sum())

    best = cost(r, t)
    for _ in range(200):
        dr = Rotation.from_rotvec(rng.normal(scale=1e-2, size=3)).as_matrix()
        assert cost(dr @ r, t + rng.normal(scale=1e-2, size=3)) >= best - 1e-12


def test_rotation_from_covariance_zero_is_identity_and_bad_shape_raises():
    np.testing.assert_allclose(rotation_from_covariance(np.zeros((2, 3, 3))), np.broadcast_to(np.eye(3), (2, 3, 3)))
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
        rotation_from_covariance(np.zeros((3, 4)))
    with pytest.raises(ValueError, match="same N"):
        weighted_kabsch(np.zeros((4, 3)), np.zeros((5, 3)))


def test_rigid_to_matrix():
    rng = np.random.default_rng(5)
    r, t = _random_rigid(rng, (6,))
    m = rigid_to_matrix(r, t)
    assert m.shape == (6, 4, 4)
    x = rng.normal(size=(6, 3))
    homog = np.einsum("nab,nb->na", m, np.c_[x, np.ones(6)])
    np.testing.assert_allclose(homog[:, :3], np.einsum("nab,nb->na", r, x) + t)
    np.testing.assert_allclose(homog[:, 3], 1.0)
