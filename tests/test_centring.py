"""Centring on the feet (Normalization.fit_standing) and moved levels (GraphLevel.translated)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from hmc_usd.geometry.normalize import Normalization
from hmc_usd.model.graph_tensors import build_levels
from toy import toy_character


def test_translated_moves_the_rest_only():
    lev = build_levels([toy_character([(10, 9), (8, 7)])])[0]
    moved = lev.translated(torch.tensor([0.1, -0.2, 0.3]))
    assert torch.allclose(moved.rest - lev.rest, torch.tensor([0.1, -0.2, 0.3]).expand_as(lev.rest))
    assert moved.adj is lev.adj and moved.faces is lev.faces and lev.rest is not moved.rest


def _standing(prop_x: float, prop_z: float):
    """Two feet at x = ±0.2 (the mid-plane x = 0.5, z = -0.3), a body, and a long prop held out at one side."""
    parts = []
    for dx in (-0.2, 0.2):
        parts.append(trimesh.creation.box(extents=(0.1, 0.1, 0.3)).apply_translation((0.5 + dx, 0.05, -0.3)))
    parts.append(trimesh.creation.box(extents=(0.6, 1.6, 0.3)).apply_translation((0.5, 0.9, -0.3)))
    parts.append(trimesh.creation.box(extents=(0.1, 1.0, 0.1)).apply_translation((0.5 + prop_x, 1.2, -0.3 + prop_z)))
    m = trimesh.util.concatenate(parts)
    return np.asarray(m.vertices), np.asarray(m.faces)


@pytest.mark.parametrize("prop_x,prop_z", [(0.0, 0.0), (-1.2, 0.0), (0.9, 0.5)])
def test_fit_standing_centres_on_the_feet_whatever_the_prop(prop_x, prop_z):
    v, f = _standing(prop_x, prop_z)
    n = Normalization.fit_standing(v, f)
    box = Normalization.fit(v)
    np.testing.assert_allclose(n.center[[0, 2]], [0.5, -0.3], atol=1e-12)
    assert n.center[1] == box.center[1] and n.scale == box.scale  # height and vertical centre as fit()
    if prop_x:
        assert abs(box.center[0] - 0.5) > 0.2  # the bounding box is off the body


def test_fit_standing_falls_back_and_checks_its_slab():
    v, f = _standing(0.0, 0.0)
    np.testing.assert_array_equal(Normalization.fit_standing(v, np.zeros((0, 3), int)).center, Normalization.fit(v).center)
    with pytest.raises(ValueError):
        Normalization.fit_standing(v, f, slab=0.0)
