"""``--method hmc``: the trained HMC model behind the method interface.

Target-side work happens once: normalise, reduce to the working mesh, build
the K-level hierarchy, predict skinning and rest codes.  Per frame only the
source pose encoder, the decoder and the final LBS run, batched over chunks
of frames.  The final LBS runs on the **full-resolution** target with the
level-0 handle weights lifted through the working-mesh map, so the output
keeps every vertex of the artist's mesh and is exactly an LBS rig with
P·(K+1) handles (what ``--rig`` writes).  That LBS is left to
:class:`~hmc_usd.structures.MethodOutput` (``points=None``): the writer skins
and writes a chunk of frames at a time.  Detail transfer (on by default,
``detail``) adds, per chunk, the source motion that the source's own part rig
misses (:mod:`hmc_usd.geometry.detail`); the source's pose codes are computed
once per frame for both of its retargets (``HMC.source_work``).
"""

from __future__ import annotations

import math
import time

import numpy as np
import scipy.sparse as sp

from ..errors import BadInputError
from ..geometry.normalize import Normalization
from ..structures import MethodOutput
from .base import Method
from .humanoid import with_fallback


def _flag(value, name: str) -> bool:
    """A boolean option that may come as text from ``--method hmc:NAME=VALUE``."""
    if isinstance(value, str):
        if value.lower() not in ("1", "true", "yes", "0", "false", "no"):
            raise BadInputError(f"hmc: {name} must be true or false, got {value!r}")
        return value.lower() in ("1", "true", "yes")
    return bool(value)


def sparsify_rows(w: np.ndarray, k: int) -> sp.csr_matrix:
    """Keep the ``k`` largest entries per row of ``w`` (V, H), renormalised to sum 1: CSR (V, H)."""
    w = np.asarray(w, dtype=np.float64)
    v, h = w.shape
    k = min(k, h)
    idx = np.argpartition(-w, k - 1, axis=1)[:, :k] if k < h else np.broadcast_to(np.arange(h), (v, h))
    vals = np.take_along_axis(w, idx, axis=1).clip(min=0.0)
    s = vals.sum(axis=1, keepdims=True)
    vals = np.where(s > 0, vals / np.where(s > 0, s, 1.0), 1.0 / k)
    return sp.csr_matrix((vals.ravel(), idx.ravel(), np.arange(0, v * k + 1, k)), shape=(v, h))


class HMCMethod(Method):
    """Hierarchical mesh coarsening retargeting with trained weights.

    Parameters
    ----------
    checkpoint : str, optional
        A checkpoint written by ``hmc-usd train``; default: the shipped weights
        (verified against their recorded SHA-256).
    working_vertices : int, optional
        Working-mesh size; default: the value the model was trained with.
    chunk : int
        Frames per batched forward pass.
    influences : int
        Handles kept per vertex in the final full-resolution LBS.
    translation, root_travel, joint_source : str, optional
        Override the checkpoint's weightless settings (see :class:`~hmc_usd.model.hmc.HMCConfig`),
        e.g. ``translation="decoder"`` for a character whose parts do not follow the training
        rig's joint tree (the shipped model uses ``"fk"`` and ``"hip"``).
    rotation_sharpness : float, optional
        Override the exponent p of the source rotation fit (weights ``w^p``; the
        shipped model's value, 2, was chosen on the validation pairs).  Larger p gives
        better rec. / cyc. and worse real-set ret. (BENCHMARKS.md "## Training", stage 3).
    densify : bool
        Default True.  Subdivide meshes with at most a quarter of ``working_vertices``
        (after welding seams; flat midpoint rounds, surface unchanged) so a low-poly
        character reaches about the vertex density the model was trained on.  On the
        real set (RiggedFigure: 370 vertices, 130 after welding) the shipped model's
        ret. PMD is 1.33 with it and 2.42 without; rec. of RiggedFigure 0.16 vs 0.34,
        while RiggedSimple's rec. is slightly worse with it (0.40 vs 0.39).  Meshes of
        700–2,500 vertices are used as they are.
    detail : bool
        Default True.  Detail transfer (:mod:`hmc_usd.geometry.detail`): the source is also
        retargeted onto itself, and the motion its own part rig misses (per vertex, in the
        blended part frame) is carried to the matched target vertices and added to the
        target's LBS.  The points are then the rig plus that offset (``MethodOutput.detail``);
        ``part_weights`` / ``part_transforms`` (what ``--rig`` writes) stay the LBS rig, so
        the rig layer differs from the points by the detail (the writer's ``rig_max_error``).
        With a copy of the source's own mesh as the target the source frames come back
        exactly (so rec. tasks on such targets stop measuring the rig).  On the validation
        pairs ret. is unchanged within noise (1.968 → 1.965 ×10⁻², 63 of 120 pairs better);
        the test sets' figures are in BENCHMARKS.md (``hmc`` against ``hmc:detail=false``).
    rest_align : bool, optional
        Default: on for models with ``translation="fk"`` (the shipped one).  Rest-pose independence: each tree part's decoded rotation is composed
        with the rotation that turns the target's rest bone onto the source's
        (:meth:`hmc_usd.model.hmc.HMC.rest_alignment`, through the predicted joint points), so
        the target takes the source's *pose* — where its arms, legs and head point — whatever
        rest pose either was delivered in.  Rest differences under 5° are ignored, full from
        15° (``HMCConfig.rest_dead_zone``).  Needs a model with ``translation="fk"``.
    pieces : bool
        Default True.  Piece-aware skinning (:mod:`hmc_usd.geometry.pieces`): a welded piece of
        the target that is small against its part or dominated by one part (a robot plate, a
        bolt, an eye) moves rigidly with one blended transform — an extra handle of the rig —
        instead of stretching between parts.  A one-piece mesh is unchanged.
    fallback : bool
        Default True.  When the source or the target is not humanoid (the model's predicted
        joint tree against a humanoid template, :mod:`hmc_usd.methods.humanoid`), the output is
        ``nn-transfer``'s and ``info`` records ``fallback: "nn-transfer"`` with both scores.
    detail_sigma : float
        Attenuation scale of the detail in unit-height space: a target vertex whose matched
        source vertex is d away gets ``exp(−(d/σ)²)`` of it (0: no attenuation).  0.02,
        chosen on the validation pairs (``benchmarks/detail_val.py``).
    """

    name = "hmc"

    def __init__(self, checkpoint: str | None = None, working_vertices: int | None = None, chunk: int = 32,
                 influences: int = 8, densify=True, translation: str | None = None, root_travel: str | None = None,
                 rotation_sharpness: float | str | None = None, joint_source: str | None = None, detail=True, detail_sigma=0.02,
                 rest_align=None, pieces=True, fallback=True):
        from ..model.checkpoint import load_default, load_model

        overrides = {k: v for k, v in (("translation", translation), ("root_travel", root_travel),
                                       ("joint_source", joint_source)) if v is not None}
        if rotation_sharpness is not None:
            try:
                overrides["rotation_sharpness"] = float(rotation_sharpness)
            except (TypeError, ValueError):
                raise BadInputError(f"hmc: rotation_sharpness must be a number, got {rotation_sharpness!r}") from None
            if not math.isfinite(overrides["rotation_sharpness"]):
                raise BadInputError(f"hmc: rotation_sharpness must be finite, got {rotation_sharpness!r}")
        try:
            if checkpoint:
                self.model, self.meta = load_model(checkpoint, overrides=overrides)
            else:
                self.model, self.meta = load_default(overrides)
        except ValueError as exc:  # a bad override value
            raise BadInputError(f"hmc: {exc}") from None
        cfg = self.model.config
        if rest_align is None:
            cfg.rest_align = cfg.translation == "fk" and bool(cfg.part_parents)
        else:
            cfg.rest_align = _flag(rest_align, "rest_align")
            if cfg.rest_align and cfg.translation != "fk":
                raise BadInputError("hmc: rest_align needs a model with translation='fk'")
        self.checkpoint = checkpoint
        self.working_vertices = int(working_vertices or self.meta.get("working_vertices", 2000))
        self.chunk = int(chunk)
        self.influences = int(influences)
        self.densify = _flag(densify, "densify")
        self.detail = _flag(detail, "detail")
        self.pieces = _flag(pieces, "pieces")
        self.fallback = _flag(fallback, "fallback")
        try:
            self.detail_sigma = float(detail_sigma)
        except (TypeError, ValueError):
            raise BadInputError(f"hmc: detail_sigma must be a number, got {detail_sigma!r}") from None
        if not (math.isfinite(self.detail_sigma) and self.detail_sigma >= 0):
            raise BadInputError(f"hmc: detail_sigma must be >= 0, got {detail_sigma!r}")

    def describe(self) -> dict:
        cfg = self.model.config
        return {
            "method": self.name,
            "modelChecksum": self.meta.get("sha256", ""),
            "modelName": self.meta.get("name", self.checkpoint or "hmc_default"),
            "levels": int(cfg.levels),
            "parts": int(cfg.parts),
            "translation": str(cfg.translation),
            "rootTravel": str(cfg.root_travel),
            "rotationSharpness": float(cfg.rotation_sharpness),
            "jointRegressor": bool(cfg.joint_regressor),
            "jointSource": str(cfg.joint_source),
            "restAlign": bool(cfg.rest_align),
            "workingVertices": self.working_vertices,
            "densify": self.densify,
            "detail": self.detail,
            "detailSigma": self.detail_sigma,
            "pieces": self.pieces,
            "humanoidFallback": self.fallback,
        }

    def _prepare(self, rest: np.ndarray, faces: np.ndarray):
        """Normalisation, working mesh and packed level tensors of one character."""
        from ..geometry.coarsen import build_hierarchy, working_mesh
        from ..geometry.mesh import TriMesh
        from ..model.graph_tensors import build_levels, hierarchy_from_arrays

        norm = Normalization.fit(rest)
        full = TriMesh(norm.apply(rest), np.asarray(faces, dtype=np.int64))
        work = working_mesh(full, target_vertices=self.working_vertices, densify=self.densify)
        hier = build_hierarchy(work.mesh, levels=self.model.config.levels,
                               ratio=float(self.meta.get("ratio", 0.6)), eps=float(self.meta.get("eps", 0.01)))
        data = hierarchy_from_arrays([m.vertices for m in hier.meshes], [m.faces for m in hier.meshes],
                                     hier.graphs, hier.A_inv, hier.A)
        return norm, full, work, build_levels([data])

    @with_fallback
    def retarget(self, source_rest, source_faces, source_frames, target_rest, target_faces, progress=None):
        import torch

        from ..geometry.coarsen import map_to_surface

        frames = np.asarray(source_frames, dtype=np.float64)
        t_count = len(frames)
        t0 = time.perf_counter()
        s_norm, s_full, s_work, s_levels = self._prepare(source_rest, source_faces)
        t_norm, t_full, t_work, t_levels = self._prepare(target_rest, target_faces)
        # Source poses at working resolution: each working vertex follows its
        # nearest point on the full source surface (displacement transfer).
        to_work, _ = map_to_surface(s_work.mesh.vertices, s_full)
        work_rest = s_work.mesh.vertices

        weights = None
        chunks, src_chunks = [], []  # per chunk of frames: the target's and (detail) the source's own rig
        with torch.no_grad():
            src = self.model.encode(s_levels)
            tgt = self.model.encode(t_levels)
            t1 = time.perf_counter()
            for start in range(0, t_count, self.chunk):
                block = s_norm.apply(frames[start:start + self.chunk])
                disp = np.stack([to_work @ (f - s_full.vertices) for f in block])
                pose = torch.as_tensor(work_rest[None] + disp, dtype=torch.float32)
                work = self.model.source_work(src, pose)
                out = self.model.retarget(src, pose, tgt, work=work)
                w, m = out.final_handles()
                if weights is None:
                    weights = w.double().numpy()
                chunks.append(m.double().numpy())
                if self.detail:
                    # the source onto itself: its own part rig, whose misses are the detail
                    src_chunks.append(self.model.retarget(src, pose, src, work=work).final_handles()[1].double().numpy())
                if progress:
                    progress(min(start + self.chunk, t_count), t_count)
        transforms = t_norm.invert_transforms(np.concatenate(chunks))
        full_weights = sparsify_rows(t_work.lift @ weights, self.influences)
        info = self.describe()
        rig_weights, plan = full_weights, None
        if self.pieces:
            from ..geometry.pieces import apply_plan, plan_pieces

            plan = plan_pieces(target_rest, target_faces, full_weights, self.model.config.parts)
            rig_weights, transforms = apply_plan(full_weights, transforms, plan)
            info["rigidPieces"] = int(len(plan.rigid))
        part_weights = np.asarray(rig_weights.todense(), dtype=np.float32)
        detail = None
        if self.detail:
            # the source's own handle weights are its encoding's (frame-independent)
            src_weights = src.handle_weights[0].double().numpy()
            detail = self._detail(s_full, frames, s_norm, s_work.lift @ src_weights, np.concatenate(src_chunks),
                                  t_full, full_weights, np.concatenate(chunks), t_norm.scale,
                                  rigid=None if plan is None else plan.rigid_vertices)
            info["detailMax"] = detail.magnitude()
        info["timings"] = {"setup": t1 - t0, "frames": time.perf_counter() - t1}
        # An exact rig on the full-resolution target: the points are
        # lbs(target_rest, part_weights, transforms), skinned on demand (streamed).
        return MethodOutput(None, part_weights, transforms, info,
                            rest_vertices=np.asarray(target_rest, dtype=np.float64), detail=detail)

    def _detail(self, s_full, frames, s_norm, src_weights, src_transforms, t_full, t_weights, t_transforms, t_scale,
                rigid=None):
        """:class:`~hmc_usd.geometry.detail.DetailTransfer` from the source's self-retarget rig.

        Both characters in unit-height space (``*_full.vertices`` are normalised); the
        target rig's transforms there give the rotations that re-pose the detail.
        """
        from ..geometry.detail import DetailTransfer, dominant_parts, part_correspondence, source_detail

        parts = self.model.config.parts
        src_w = sparsify_rows(src_weights, self.influences)
        index, dist = part_correspondence(t_full.vertices, dominant_parts(t_weights, parts),
                                          s_full.vertices, dominant_parts(src_w, parts))
        gain = np.exp(-(dist / self.detail_sigma) ** 2) if self.detail_sigma > 0 else np.ones(len(dist))
        if rigid is not None:
            gain = np.where(rigid, 0.0, gain)  # a rigid piece takes no per-vertex detail
        # Only the source vertices some target vertex takes detail from (most, across
        # characters of other shapes, get none), a chunk of frames at a time: the held
        # detail is (used vertices, T, 3) float32, never a float64 copy of every frame.
        keep = gain > 1e-6
        rows, index = np.unique(index[keep], return_inverse=True)
        full_index = np.zeros(len(gain), dtype=np.int64)
        full_index[keep] = index
        gain = np.where(keep, gain, 0.0)  # DetailTransfer skips vertices of gain 0
        local = np.empty((len(rows), len(frames), 3), dtype=np.float32)
        for a in range(0, len(frames) if len(rows) else 0, self.chunk):
            b = min(a + self.chunk, len(frames))
            local[:, a:b] = source_detail(s_full.vertices, s_norm.apply(frames[a:b]), src_w, src_transforms[a:b],
                                          rows)
        return DetailTransfer(local, full_index, gain, t_weights, t_transforms, t_scale, distance=dist)
