"""Kabsch, LBS, graph conv and sparse-op checks for hmc_usd.model (torch)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import torch
from scipy.spatial.transform import Rotation

from hmc_usd.model.graph_conv import EdgeConvMax, MeanGraphConv, edge_index, mean_graph_conv_naive
from hmc_usd.model.graph_tensors import GraphLevel, LevelData, SparseOp, build_levels, mean_aggregation
from hmc_usd.model.lbs import lbs, lbs_naive
from hmc_usd.model.part_transforms import (
    compose,
    matrix_to_rotation_6d,
    rotation_6d_to_matrix,
    weighted_kabsch,
)
from toy import face_graph, toy_character, tube


def _level(n_around=8, n_height=6, copies=1, radius=0.15):
    chars = []
    for i in range(copies):
        v, f = tube(n_around, n_height + i, radius * (1 + 0.3 * i))
        chars.append(LevelData(v, f, face_graph(f, len(v))))
    return GraphLevel(chars, dtype=torch.float64)


def test_kabsch_recovers_known_rotations_and_translations():
    lev = _level(copies=2)
    rng = np.random.default_rng(0)
    p = 3
    # One-hot parts: random vertex → part assignment, each part rigidly moved.
    labels = rng.integers(0, p, lev.n_vertices)
    w = torch.nn.functional.one_hot(torch.from_numpy(labels), p).double()
    rots = Rotation.random(2 * 2 * p, random_state=1).as_matrix().reshape(2, 2, p, 3, 3)
    trans = rng.normal(size=(2, 2, p, 3))
    rest = lev.rest
    posed = torch.zeros(2, lev.n_vertices, 3, dtype=torch.float64)
    for b in range(2):
        for i in range(lev.n_vertices):
            s, j = int(lev.seg_id[i]), labels[i]
            posed[b, i] = torch.from_numpy(rots[b, s, j] @ rest[i].numpy() + trans[b, s, j])
    r, c_rest, c_posed = weighted_kabsch(rest, posed, w, lev)
    assert r.shape == (2, 2, p, 3, 3) and c_rest.shape == (2, p, 3) and c_posed.shape == (2, 2, p, 3)
    np.testing.assert_allclose(r.numpy(), rots, atol=1e-9)
    # centroid moves like a point under the part's rigid motion
    expect = np.einsum("bsjxy,sjy->bsjx", rots, c_rest.numpy()) + trans
    np.testing.assert_allclose(c_posed.numpy(), expect, atol=1e-9)


def test_kabsch_never_returns_a_reflection():
    lev = _level()
    rest = lev.rest
    w = torch.ones(lev.n_vertices, 1, dtype=torch.float64)
    # A mirror image: the best orthogonal map is a reflection; Kabsch must give det = +1.
    mirror = rest * torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)
    noisy = mirror[None] + 0.01 * torch.randn(4, *rest.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    r, _, _ = weighted_kabsch(rest, noisy, w, lev)
    det = torch.linalg.det(r)
    np.testing.assert_allclose(det.numpy(), 1.0, atol=1e-9)
    np.testing.assert_allclose((r.transpose(-1, -2) @ r).numpy(), np.broadcast_to(np.eye(3), r.shape), atol=1e-9)


def test_kabsch_soft_weights_match_rigid_motion_and_empty_parts_are_identity():
    lev = _level()
    rest = lev.rest
    rng = np.random.default_rng(3)
    w = torch.from_numpy(rng.random((lev.n_vertices, 3)))
    w[:, 2] = 0.0  # an empty part
    rot = Rotation.from_rotvec([0.3, -1.2, 0.5]).as_matrix()
    posed = (rest @ torch.from_numpy(rot).T + torch.tensor([0.1, 0.2, -0.3], dtype=torch.float64))[None]
    r, _, _ = weighted_kabsch(rest, posed, w, lev)
    np.testing.assert_allclose(r[0, 0, 0].numpy(), rot, atol=1e-9)
    np.testing.assert_allclose(r[0, 0, 1].numpy(), rot, atol=1e-9)
    np.testing.assert_allclose(r[0, 0, 2].numpy(), np.eye(3), atol=1e-12)


def test_rotation_6d_roundtrip_and_orthonormal():
    rots = torch.from_numpy(Rotation.random(50, random_state=2).as_matrix())
    np.testing.assert_allclose(rotation_6d_to_matrix(matrix_to_rotation_6d(rots)).numpy(), rots.numpy(), atol=1e-12)
    r = rotation_6d_to_matrix(torch.randn(100, 6, dtype=torch.float64))
    np.testing.assert_allclose(torch.linalg.det(r).numpy(), 1.0, atol=1e-9)


def test_lbs_one_hot_weights_equal_the_rigid_motion():
    lev = _level()
    rest = lev.rest
    p = 4
    w = torch.zeros(lev.n_vertices, p, dtype=torch.float64)
    w[:, 2] = 1.0
    rot = torch.from_numpy(Rotation.random(3 * p, random_state=4).as_matrix()).reshape(3, 1, p, 3, 3)
    c = torch.randn(1, p, 3, dtype=torch.float64)
    t = torch.randn(3, 1, p, 3, dtype=torch.float64)
    m = compose(rot, c.expand(3, 1, p, 3), t)
    out = lbs(rest, w, m, lev)
    for b in range(3):
        expect = (rest - c[0, 2]) @ rot[b, 0, 2].T + c[0, 2] + t[b, 0, 2]
        np.testing.assert_allclose(out[b].numpy(), expect.numpy(), atol=1e-12)


@pytest.mark.parametrize("copies,batch,handles", [(1, 1, 1), (1, 3, 5), (2, 2, 4), (3, 1, 2)])
def test_lbs_matches_naive_loop(copies, batch, handles):
    lev = _level(n_around=5, n_height=4, copies=copies)
    g = torch.Generator().manual_seed(copies * 10 + handles)
    w = torch.rand(lev.n_vertices, handles, dtype=torch.float64, generator=g)
    w = w / w.sum(1, keepdim=True)
    m = torch.randn(batch, copies, handles, 4, 4, dtype=torch.float64, generator=g)
    rest = lev.rest
    np.testing.assert_allclose(lbs(rest, w, m, lev).numpy(), lbs_naive(rest, w, m, lev.seg_id).numpy(), atol=1e-10)
    # batched rest positions too
    rest_b = rest[None] + torch.randn(batch, *rest.shape, dtype=torch.float64, generator=g)
    np.testing.assert_allclose(lbs(rest_b, w, m, lev).numpy(), lbs_naive(rest_b, w, m, lev.seg_id).numpy(), atol=1e-10)


def test_mean_graph_conv_matches_naive_and_batches():
    v, f = tube(6, 5)
    g = face_graph(f, len(v))
    g = g.tolil()
    g[0, 0] = 1.0  # a self loop in the input graph must be ignored
    g = g.tocsr()
    adj = SparseOp(mean_aggregation(g), torch.float64)
    torch.manual_seed(0)
    for c_in, c_out in [(6, 16), (16, 4)]:
        conv = MeanGraphConv(c_in, c_out).double()
        x = torch.randn(3, len(v), c_in, dtype=torch.float64)
        out = conv(x, adj)
        nb = [sorted(set(g[i].indices) - {i}) for i in range(len(v))]
        for b in range(3):
            ref = mean_graph_conv_naive(x[b], nb, conv.self_lin.weight, conv.self_lin.bias, conv.nbr_lin.weight)
            np.testing.assert_allclose(out[b].detach().numpy(), ref.detach().numpy(), atol=1e-10)


def test_sparse_op_gradient_matches_dense():
    m = sp.random(7, 5, density=0.4, random_state=0, format="csr")
    op = SparseOp(m, torch.float64)
    x = torch.randn(2, 5, 3, dtype=torch.float64, requires_grad=True)
    torch.autograd.gradcheck(lambda t: op @ t, (x,))
    np.testing.assert_allclose((op @ x).detach().numpy(), (op.dense() @ x).detach().numpy(), atol=1e-12)


def test_edgeconv_max_matches_naive():
    v, f = tube(5, 4)
    g = face_graph(f, len(v))
    conv = EdgeConvMax(3, 4).double()
    x = torch.randn(2, len(v), 3, dtype=torch.float64)
    out = conv(x, edge_index(g))
    for b in range(2):
        for i in range(len(v)):
            nb = list(g[i].indices) + [i]
            msg = torch.relu(conv.lin(torch.cat([x[b, i].expand(len(nb), 3), x[b, nb] - x[b, i]], -1)))
            np.testing.assert_allclose(out[b, i].detach().numpy(), msg.max(0).values.detach().numpy(), atol=1e-12)


def test_build_levels_packs_and_checks_shapes():
    chars = [toy_character(((8, 6), (6, 4))), toy_character(((9, 7), (5, 4)), radius=0.2)]
    levels = build_levels(chars)
    assert levels[0].n_segments == 2 and levels[0].a_inv.shape == (levels[0].n_vertices, levels[1].n_vertices)
    assert levels[1].a_inv is None
    assert (levels[0].offsets.diff() == torch.tensor([8 * 6 + 2, 9 * 7 + 2])).all()
    # block-diagonal: no aggregation crosses characters
    adj = levels[0].adj.scipy.tocoo()
    seg = levels[0].seg_id.numpy()
    assert (seg[adj.row] == seg[adj.col]).all()
    with pytest.raises(ValueError, match="A_inv"):
        build_levels([[LevelData(chars[0][0].vertices, chars[0][0].faces, chars[0][0].graph, a_inv=sp.csr_matrix((50, 3)))] + chars[0][1:]])
    with pytest.raises(ValueError, match="levels"):
        build_levels([chars[0], chars[1][:1]])


def _stack_naive(stack, x, level):
    """GCNStack as written in the paper's figure, batch-major: each conv as ``x W_self + (A x) W_nbr``,
    then the MLP over [conv outputs, broadcast global max]."""
    feats, h = [], x
    for conv, norm in zip(stack.convs, stack.norms):
        h = torch.relu(norm(conv.self_lin(h) + conv.nbr_lin(level.adj @ h)))
        feats.append(h)
    feats.append(level.broadcast(level.segment_max(h)))
    return stack.mlp(torch.cat(feats, dim=-1))


def _pool_naive(codes, weights, level, eps=1e-8):
    """Part codes by a loop over segments and parts: sum_n w_nj E_n / (sum_n w_nj + eps)."""
    b, _, d = codes.shape
    out = torch.zeros(b, level.n_segments, weights.shape[1], d, dtype=torch.float64)
    for s in range(level.n_segments):
        rows = slice(int(level.offsets[s]), int(level.offsets[s + 1]))
        for j in range(weights.shape[1]):
            w = weights[rows, j].double()
            out[:, s, j] = (w[None, :, None] * codes[:, rows].double()).sum(1) / (w.sum() + eps)
    return out


@pytest.mark.parametrize("widths", [(8, 16, 16), (32, 16, 8)])  # widening and narrowing convs
@pytest.mark.parametrize("packed", [1, 3])
@pytest.mark.parametrize("batch", [1, 4])
def test_encoder_pooled_before_its_last_layer_matches_pooling_its_output(widths, packed, batch):
    """The pose encoder (vertex-major, global max per segment, pooled before its last layer) against
    the paper's form, in float64: the codes and their gradients to the weights, poses and parameters."""
    from hmc_usd.model.graph_tensors import SparseOp
    from hmc_usd.model.retarget_layer import RetargetLayer, pool_parts, vertex_features

    torch.manual_seed(packed + batch)
    level = build_levels([toy_character([(10 + i, 9)]) for i in range(packed)])[0]
    level.rest = level.rest.double()
    level.adj = SparseOp(level.adj.scipy, torch.float64)
    layer = RetargetLayer(parts=5, code_dim=12, widths=widths, hidden=16, decoder_hidden=16, part_embed=4).double()
    with torch.no_grad():  # a trained-looking bias
        for p in layer.parameters():
            p.add_(0.3 * torch.randn_like(p))
    logits = torch.randn(level.n_vertices, 5, dtype=torch.float64, requires_grad=True)
    poses = (level.rest[None] + 0.05 * torch.randn(batch, level.n_vertices, 3, dtype=torch.float64)).requires_grad_()
    probe = torch.randn(batch, packed, 5, 12, dtype=torch.float64)

    def run(fast: bool):
        for t in [logits, poses, *layer.enc.parameters()]:
            t.grad = None
        weights = torch.softmax(logits, -1) * torch.tensor([1.0, 1, 1, 1, 0])  # part 4 has no weight at all
        if fast:
            codes = layer.encode(level, poses, weights)
        else:
            codes = _pool_naive(_stack_naive(layer.enc, vertex_features(poses, level), level), weights, level)
        (codes * probe).sum().backward()
        return [codes.detach(), logits.grad, poses.grad] + [p.grad for p in layer.enc.parameters()]

    got, want = run(True), run(False)
    assert got[0].shape == (batch, packed, 5, 12)
    for a, b in zip(got, want):
        assert torch.allclose(a, b, atol=1e-10, rtol=1e-9)
    with torch.no_grad():  # the batch-major forward and pooling an already-computed output agree too
        feats = vertex_features(poses, level)
        out = layer.enc(feats, level)
        assert torch.allclose(out, _stack_naive(layer.enc, feats, level), atol=1e-10)
        pooled = pool_parts(out.transpose(0, 1), torch.softmax(logits, -1), level)
        assert torch.allclose(pooled, _pool_naive(out, torch.softmax(logits, -1), level), atol=1e-10)
