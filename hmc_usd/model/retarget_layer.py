"""One retargeting layer of HMC (paper §3.3, fig. 4): skinning predictor, pose encoder, pose decoder.

Per-vertex input features: position (already in the normalised frame: bbox
centre at the origin, unit height) and the unit vertex normal — 6 values.

* :class:`GCNStack` — three :class:`~hmc_usd.model.graph_conv.MeanGraphConv`
  layers (LayerNorm, ReLU), their outputs concatenated with a per-character
  global max-pool of the last one, then a per-vertex MLP.
* Skinning predictor: GCNStack → softmax over P parts → ``W (N, P)``.
* Pose encoder: GCNStack → per-vertex code ``E (N, B, D)``, pooled per part
  with the skinning, ``code_j = W_j^T E / |W_j|_1`` → ``(B, S, P, D)``.
* Pose decoder: one MLP shared by all parts (plus a learned part embedding)
  from ``[code(S pose) − code(S rest), code(T rest), source part motion]`` to a
  rigid transform: 6D rotation (Gram–Schmidt) + translation of the part centroid.

Decoder choice (documented deviation): like SfPT's decoder we also feed the
*source* part motion measured on the source mesh (weighted Kabsch of the
source rest → pose with the source skinning: 6D rotation + centroid
displacement), and, with ``source_residual=True``, the output is composed on
top of it (``R = R_Δ R_S``, ``t = t_Δ + t_S``).  The last layer is zero-
initialised so an untrained layer already copies each source part's motion
onto the corresponding target part.  The Kabsch input is computed without
gradient (SVD gradients are unstable for degenerate parts).  With
``source_fit="lbs"`` the source part motion is instead the joint LBS fit of
:func:`~hmc_usd.model.part_transforms.lbs_fit` (all parts at once): better
reconstruction but slightly worse retargeting (figures in docs/experiments.md), so the
shipped model keeps Kabsch.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .graph_conv import MeanGraphConv
from .graph_tensors import GraphLevel
from .part_transforms import (
    lbs_fit,
    matrix_to_rotation_6d,
    part_centroids,
    rotation_6d_to_matrix,
    weighted_centroids,
    weighted_kabsch,
)
from .reduce import fixed_order


def vertex_normals(vertices: torch.Tensor, faces: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Area-weighted unit vertex normals: vertices (B, N, 3), faces (F, 3) int64 → (B, N, 3)."""
    tri = vertices[:, faces]  # (B, F, 3, 3)
    fn = torch.cross(tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 0], dim=-1)  # (B, F, 3), |.| = 2·area
    vn = torch.zeros_like(vertices)
    for corner in range(3):
        vn = vn.index_add(1, faces[:, corner], fn)
    return vn / (vn.norm(dim=-1, keepdim=True) + eps)


def vertex_features(vertices: torch.Tensor, level: GraphLevel, geodesic: bool = False) -> torch.Tensor:
    """(B, N, 3) normalised positions → (B, N, 6) ``[xyz, normal]``; with ``geodesic``, (B, N, 9):
    the level's rest :func:`~hmc_usd.geometry.geodesic.geodesic_features` appended
    (:attr:`GraphLevel.geodesic`; they do not move with the pose)."""
    feats = [vertices, vertex_normals(vertices, level.faces)]
    if geodesic:
        feats.append(level.geodesic.to(vertices.dtype)[None].expand(vertices.shape[0], -1, -1))
    return torch.cat(feats, dim=-1)


#: Width of :func:`vertex_features` (without and with the geodesic features).
FEATURES, GEODESIC_FEATURES = 6, 9


class GCNStack(nn.Module):
    """Graph convs (widths) → concat(all conv outputs, global max of the last) → MLP → c_out per vertex."""

    def __init__(self, c_in: int, widths, c_out: int, hidden: int):
        super().__init__()
        self.convs = nn.ModuleList()
        self.norms = nn.ModuleList()
        prev = c_in
        for w in widths:
            self.convs.append(MeanGraphConv(prev, w))
            self.norms.append(nn.LayerNorm(w))
            prev = w
        self.mlp = nn.Sequential(nn.Linear(sum(widths) + widths[-1], hidden), nn.ReLU(), nn.Linear(hidden, c_out))

    def forward(self, x: torch.Tensor, level: GraphLevel) -> torch.Tensor:
        """x : (B, N, c_in) → (B, N, c_out) (a transposed view of the vertex-major result)."""
        return self.mlp[2](self.hidden(x.transpose(0, 1).contiguous(), level)).transpose(0, 1)

    def hidden(self, x: torch.Tensor, level: GraphLevel) -> torch.Tensor:
        """Vertex-major x : (N, B, c_in) → (N, B, hidden): the MLP's first layer and ReLU (its last
        layer is linear, so a pooled output can be pooled before it, :func:`pool_parts`).

        The first layer's input ``[conv outputs, global max]`` is split by its weight's columns:
        the global max is the same for every vertex of a segment, so its share is computed once
        per segment and broadcast (the same maths as the layer over the concatenation).
        """
        feats = []
        h = x
        for conv, norm in zip(self.convs, self.norms):
            h = norm(conv.vertex_major(h, level.adj)).relu_()  # in place: LayerNorm keeps its input, not its output
            feats.append(h)
        first = self.mlp[0]
        n_local = first.in_features - h.shape[-1]
        local = F.linear(torch.cat(feats, dim=-1), first.weight[:, :n_local])
        glob = F.linear(level.segment_max(h, dim=0), first.weight[:, n_local:], first.bias)  # (S, B, hidden)
        return local.add_(level.broadcast(glob, dim=0)).relu_()


def pool_parts(codes: torch.Tensor, weights: torch.Tensor, level: GraphLevel, eps: float = 1e-8,
               linear: nn.Linear | None = None) -> torch.Tensor:
    """Part codes ``W_j^T E / |W_j|_1`` per segment: vertex-major codes (N, B, D), weights (N, P) → (B, S, P, D).

    With ``linear``, the codes are ``E = linear(codes)`` and the pooling runs before it
    (pooling is linear: ``W_j^T (H A + b) / |W_j|_1 = (W_j^T H / |W_j|_1) A + b |W_j|_1 / |W_j|_1``),
    so the layer runs on S·P rows instead of N; the result is that of pooling ``linear(codes)``.
    """
    n, b, d = codes.shape
    ws = level.segment_weights(weights)  # (N, S*P)
    with fixed_order():  # a sum over vertices: the same bits for any thread count (the layer on S·P rows too)
        total = ws.sum(0)[:, None]
        pooled = (ws.T @ codes.reshape(n, b * d)).reshape(-1, b, d).transpose(0, 1) / (total + eps)
        if linear is not None:
            pooled = F.linear(pooled, linear.weight)
            if linear.bias is not None:
                pooled = pooled + linear.bias * (total / (total + eps))
    return pooled.reshape(b, level.n_segments, weights.shape[1], pooled.shape[-1])


class PoseDecoder(nn.Module):
    """Shared per-part MLP → (R (…, 3, 3), t (…, 3)); starts at the identity (or at the source motion)."""

    def __init__(self, code_dim: int, parts: int, hidden: int, part_embed: int, source_features: bool):
        super().__init__()
        self.source_features = source_features
        self.embed = nn.Parameter(torch.randn(parts, part_embed) * 0.1) if part_embed else None
        c_in = 2 * code_dim + (9 if source_features else 0) + part_embed
        self.mlp = nn.Sequential(
            nn.Linear(c_in, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 9)
        )
        last = self.mlp[-1]
        nn.init.zeros_(last.weight)
        with torch.no_grad():
            last.bias.copy_(torch.tensor([1.0, 0, 0, 0, 1.0, 0, 0, 0, 0]))

    def forward(self, delta_code: torch.Tensor, target_code: torch.Tensor, source_motion: torch.Tensor | None):
        """delta_code (B, S, P, D), target_code (1|B, S, P, D), source_motion (B, S, P, 9) or None."""
        b, s, p, _ = delta_code.shape
        parts = [delta_code, target_code.expand(b, -1, -1, -1)]
        if self.source_features:
            parts.append(source_motion)
        if self.embed is not None:
            parts.append(self.embed.expand(b, s, p, -1))
        out = self.mlp(torch.cat(parts, dim=-1))
        return rotation_6d_to_matrix(out[..., :6]), out[..., 6:]


class RetargetLayer(nn.Module):
    """Skinning predictor + pose encoder + pose decoder of one resolution."""

    def __init__(self, parts=40, code_dim=128, widths=(32, 64, 64), hidden=128, decoder_hidden=256,
                 part_embed=16, source_residual=True, source_fit="kabsch", rotation_sharpness=1.0,
                 joint_regressor=0, geodesic=False):
        super().__init__()
        self.geodesic = bool(geodesic)
        rest_in = GEODESIC_FEATURES if self.geodesic else FEATURES
        if source_fit not in ("kabsch", "lbs"):
            raise ValueError(f"source_fit must be 'kabsch' or 'lbs', got {source_fit!r}")
        if source_fit == "lbs" and float(rotation_sharpness) != 1.0:
            raise ValueError("rotation_sharpness applies to source_fit='kabsch' only (the LBS fit solves R and t jointly)")
        self.parts = parts
        self.source_fit = source_fit
        self.rotation_sharpness = float(rotation_sharpness)
        self.source_residual = source_residual
        self.skin = GCNStack(rest_in, widths, parts, hidden)
        self.enc = GCNStack(6, widths, code_dim, hidden)
        self.dec = PoseDecoder(code_dim, parts, decoder_hidden, part_embed, source_features=source_residual)
        # Joint regressor: per-vertex log-reweighting of the skinning-overlap joint estimate
        # (kinematics.joint_points); zero-initialised, so an untrained head gives that estimate.
        self.joint_head = GCNStack(rest_in, widths, joint_regressor, hidden) if joint_regressor else None
        if self.joint_head is not None:
            nn.init.zeros_(self.joint_head.mlp[-1].weight)
            nn.init.zeros_(self.joint_head.mlp[-1].bias)

    def skinning(self, level: GraphLevel, rest: torch.Tensor | None = None) -> torch.Tensor:
        """Predicted skinning ``W (N, P)`` (rows sum to 1) of the rest mesh."""
        rest = level.rest if rest is None else rest
        return torch.softmax(self.skin(vertex_features(rest[None], level, self.geodesic), level)[0], dim=-1)

    def joint_logits(self, level: GraphLevel) -> torch.Tensor | None:
        """Joint regressor log-weights ``g (N, J)`` of the rest mesh, or None without a joint head."""
        if self.joint_head is None:
            return None
        return self.joint_head(vertex_features(level.rest[None], level, self.geodesic), level)[0]

    def encode(self, level: GraphLevel, vertices: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """Part codes of poses ``vertices (B, N, 3)`` pooled with ``weights (N, P)`` → (B, S, P, D)."""
        feats = vertex_features(vertices, level).transpose(0, 1).contiguous()  # vertex-major (N, B, 6)
        return pool_parts(self.enc.hidden(feats, level), weights, level, linear=self.enc.mlp[2])

    def source_motion(self, level: GraphLevel, pose: torch.Tensor, weights: torch.Tensor):
        """Measured source part motion (no grad): R_S (B, S, P, 3, 3), t_S (B, S, P, 3), features (B, S, P, 9)."""
        with torch.no_grad():
            fit = lbs_fit if self.source_fit == "lbs" else weighted_kabsch
            w = weights.detach()
            if self.rotation_sharpness == 1.0:
                r, c_rest, c_posed = fit(level.rest, pose, w, level)
            else:
                # Blend-zone vertices follow two parts; sharpened weights w^p fit each part's rotation
                # to its rigid core (BENCHMARKS.md "Error decomposition").  Centroids stay as they are.
                r = weighted_kabsch(level.rest, pose, w ** self.rotation_sharpness, level)[0]
                c_rest, c_posed = weighted_centroids(level.rest, pose, w, level)
            t = c_posed - c_rest
        return r, t, torch.cat([matrix_to_rotation_6d(r), t], dim=-1)

    def decode(self, delta_code, target_code, source_r=None, source_t=None, source_features=None):
        """→ rotation (B, S, P, 3, 3) and centroid translation (B, S, P, 3) of the target parts."""
        r, t = self.dec(delta_code, target_code, source_features)
        if self.source_residual:
            r = r @ source_r
            t = t + source_t
        return r, t

    @staticmethod
    def centroids(level: GraphLevel, weights: torch.Tensor) -> torch.Tensor:
        """Rest centroids of the parts (S, P, 3)."""
        return part_centroids(level.rest[None], weights, level)[0][0]
