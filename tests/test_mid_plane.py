"""HMC.mid_plane: the body's mid-plane from the model's limb joint points, against a loop of plain encodes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hmc_usd.model.graph_tensors import build_levels
from hmc_usd.model.hmc import HMC, HMCConfig
from hmc_usd.model.template import LIMB_JOINT_PARTS, TEMPLATE_PARENTS
from toy import toy_character

RES = [(10, 9), (8, 7)]
TINY = dict(widths=(8, 16, 16), hidden=16, code_dim=16, decoder_hidden=16, part_embed=4)


def _model(parents=TEMPLATE_PARENTS, parts=40):
    torch.manual_seed(0)
    return HMC(HMCConfig(levels=1, parts=parts, part_parents=parents, joint_regressor=True, **TINY)).eval()


def test_translated_moves_the_rest_only():
    lev = build_levels([toy_character(RES)])[0]
    moved = lev.translated(torch.tensor([0.1, -0.2, 0.3]))
    assert torch.allclose(moved.rest - lev.rest, torch.tensor([0.1, -0.2, 0.3]).expand_as(lev.rest))
    assert moved.adj is lev.adj and moved.faces is lev.faces and lev.rest is not moved.rest


@pytest.mark.parametrize("passes", [1, 2, 3])
def test_mid_plane_against_repeated_encodes(passes):
    model = _model()
    levels = build_levels([toy_character(RES)])
    total = torch.zeros(3)
    for _ in range(passes):  # the slow twin: move, encode, add the limb joints' mean (x and z)
        enc = model.encode([lev.translated(-total) for lev in levels], codes=False)
        q = torch.stack([j for j in enc.joints if j is not None]).mean(0)[0]
        total = total + q[list(LIMB_JOINT_PARTS)].mean(0) * torch.tensor([1.0, 0.0, 1.0])
    got = model.mid_plane(levels, passes=passes)
    assert got.shape == (1, 3) and float(got[0, 1]) == 0.0
    np.testing.assert_allclose(got[0].numpy(), total.detach().numpy(), atol=1e-6)


def test_mid_plane_is_zero_for_another_part_tree():
    model = _model(parents=(-1, 0, 1), parts=6)
    assert torch.equal(model.mid_plane(build_levels([toy_character(RES)])), torch.zeros(1, 3))
