"""``--method hmc``: the trained HMC model behind the method interface.

Every (source, target) pair first takes its route, decided in one place
(:meth:`HMCMethod.route`, :mod:`hmc_usd.methods.route`, every threshold in one table):
``copy`` when the target is the source's own surface, ``nn-transfer`` when either is not
humanoid, else the model as below; ``info["route"]`` says which and why.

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
once per frame for both of its retargets (``HMC.source_work``), and for every
target of :meth:`HMCMethod.retarget_many`.  Each character's frame-independent
setup is cached on the instance (keyed by its rest mesh), so a long-lived
method (a batch worker) pays a target's setup once.
"""

from __future__ import annotations

import copy
import functools
import math
import time

import numpy as np

from ..errors import BadInputError
from ..geometry.normalize import Normalization
from ..geometry.skinning import top_k_rows
from ..structures import MethodOutput
from .base import Method, option_flag
from .route import PATHS, THRESHOLDS, Route


def _flag(value, name: str) -> bool:
    """A boolean option that may come as text from ``--method hmc:NAME=VALUE`` (:func:`~.base.option_flag`)."""
    return option_flag(value, name, "hmc")


# Every threshold of the route (re-posing, builds, mirror limbs, humanoid, copy) is in
# route.THRESHOLDS: a character whose rest differs from the model's rest template by more than
# ``repose_degrees`` on some part (after the dead zone) is re-posed into the template before its
# skinning is predicted, ``repose_steps`` times, each from the skinning predicted on the last, and
# kept only when the re-posed mesh's own joint points are within ``repose_converged`` of the first
# difference (and under ``repose_degrees``) from the template.


@functools.lru_cache(maxsize=4)
def _rest_template(parents: tuple):
    """The shipped model's rest template (``model/weights/rest_template.json``, written by
    ``scripts/make_rest_template.py``): joint points (1, J, 3), or None for another part tree.
    Read once per process (shared: never modify the tensor)."""
    import json
    from pathlib import Path

    import torch

    path = Path(__file__).resolve().parents[1] / "model" / "weights" / "rest_template.json"
    data = json.loads(path.read_text())
    if tuple(data["part_parents"]) != tuple(parents):
        return None
    return torch.tensor(data["joints"], dtype=torch.float32)[None]


def _mirror_parts(joints: np.ndarray, tol: float | None = None) -> list:
    """Pairs (j, k) of tree parts mirrored across x = 0 in a rest (joints (J, 3), unit height), both ways."""
    tol = THRESHOLDS.mirror_tolerance if tol is None else tol
    out = []
    flip = np.array([-1.0, 1.0, 1.0])
    for j, q in enumerate(joints):
        if abs(q[0]) < tol:
            continue
        k = int(np.argmin(np.linalg.norm(joints - q * flip, axis=1)))
        if k != j and np.linalg.norm(joints[k] - q * flip) < tol:
            out.append((j, k))
    return out


def torso_parts(joints: np.ndarray, parents, up: float | None = None) -> tuple:
    """Tree parts whose bone points up in a rest (joints (J, 3), Y up) — the spine, the neck, the head —
    and those pointing sideways off them (the clavicles).

    Rest alignment leaves them alone: the rest poses characters are delivered in differ in the
    limbs (T, A, arms forward, legs apart, knees bent), while between two upright bodies the torso's
    estimated joint points differ with body shape, not pose (a belly tilts the lower spine).
    A part's bone is its joint point → the mean of its children's; a leaf follows its parent.
    """
    up = THRESHOLDS.torso_up if up is None else up
    j = len(parents)
    out = []
    for p in range(j):
        kids = [c for c in range(j) if parents[c] == p]
        if not kids:
            if parents[p] >= 0 and parents[p] in out:
                out.append(p)
            continue
        b = joints[kids].mean(0) - joints[p]
        if b[1] > up * np.linalg.norm(b):
            out.append(p)
        elif parents[p] in out and abs(b[0]) > up * np.linalg.norm(b):
            out.append(p)  # the shoulder girdle: sideways off the chest, it moves with it in every rest
    return tuple(out)


def _down_parts(joints: np.ndarray, parents, down: float | None = None) -> list:
    """Tree parts whose bone points down in a rest (joints (J, 3), Y up): the legs."""
    down = THRESHOLDS.legs_down if down is None else down
    out = []
    for p in range(len(parents)):
        kids = [c for c in range(len(parents)) if parents[c] == p]
        if kids:
            b = joints[kids].mean(0) - joints[p]
            if b[1] < -down * np.linalg.norm(b):
                out.append(p)
    return out


def _is_build(mesh) -> bool:
    """Whether a mesh is a build of pieces: several welded pieces and none with half its vertices."""
    from ..geometry.pieces import welded_pieces

    counts = np.bincount(welded_pieces(mesh.vertices, mesh.faces))
    return len(counts) > 1 and counts.max() <= THRESHOLDS.build_largest_piece * len(mesh.vertices)


#: The shipped heads (:data:`hmc_usd.model.records.HEADS`): (kind, the method option that turns
#: it off, the key of its checksum in :meth:`HMCMethod.describe`).
HEAD_OPTIONS = (("builds", "builds", "buildsModelChecksum"), ("rest", "rest_head", "restModelChecksum"))


def recorded_checksums(options: dict) -> dict:
    """The checksums an ``hmc`` result made with these method options records, as
    :meth:`HMCMethod.describe` has them: ``modelChecksum`` (the weights' SHA-256),
    ``buildsModelChecksum`` and ``restModelChecksum`` (the shipped heads', empty when unused),
    ``jointRefinementChecksum`` (the shipped joint refinement's, likewise);
    without loading the weights or importing torch: the batch client compares them with a
    layer's record.  The heads go with the shipped weights only (a checkpoint file equal to
    them counts)."""
    from ..model.records import default_sha256, head_sha256, refinement_sha256, sha256

    default = default_sha256()
    weights = sha256(options["checkpoint"]) if options.get("checkpoint") else default
    out = {"modelChecksum": weights}
    # the rest head re-poses rests for rest_align with repose=true (off by default), with the shipped (FK) weights
    align = options.get("rest_align")
    aligned = (options.get("translation") or "fk") == "fk" if align is None else _flag(align, "rest_align")
    aligned = aligned and _flag(options.get("repose", False), "repose")
    for kind, option, key in HEAD_OPTIONS:
        flag = options.get(option)
        use = weights == default and (flag is None or _flag(flag, option)) and (kind != "rest" or aligned)
        out[key] = head_sha256(kind) if use else ""
    flag = options.get("joint_refinement")
    use = weights == default and (flag is None or _flag(flag, "joint_refinement"))
    refinements = ["default"] + (["builds"] if out["buildsModelChecksum"] else [])
    out["jointRefinementChecksum"] = "+".join(filter(None, (refinement_sha256(h) for h in refinements))) if use else ""
    return out


def _off_template(template, joints, cfg, fixed, dead_zone=(0.0, 0.0)):
    """(D, degrees): the rotations (S, J, 3, 3) that turn the rest told by ``joints`` (S, J, 3) onto
    the rest ``template`` (1, J, 3) (:func:`~hmc_usd.model.kinematics.rest_alignment`, bones of at
    least ``cfg.rest_min_bone``, the ``fixed`` parts left alone), and the largest of their angles."""
    from ..model.kinematics import matrix_axis_angle, rest_alignment

    d = rest_alignment(template.expand_as(joints).to(joints.dtype), joints, cfg.part_parents, dead_zone,
                       min_length=cfg.rest_min_bone, fixed=fixed)
    return d, math.degrees(float(matrix_axis_angle(d)[1].max()))


def _rest_note(enc) -> str:
    """How a character's rest was read (``info`` ``sourceRest`` / ``targetRest``): "as delivered",
    "re-posed (default heads)" / "(builds head)" / "(rest head)", or "not trusted" (a re-posing that did not
    converge: ``rest_align`` then leaves the pair's rests alone)."""
    if enc.reposed:
        return f"re-posed ({enc.reposed})"
    return "as delivered" if enc.rest_reliable else "not trusted"


def _from_rest(m, g):
    """Handle transforms (B, H, 4, 4) of a re-posed rest, made to act on the delivered rest: ``M_h G_part(h)``."""
    if g is None:
        return m
    return m @ g[0].repeat(m.shape[1] // g.shape[1], 1, 1)[None]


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
        exactly (so rec. tasks on such targets stop measuring the rig).  The test sets' figures
        are in BENCHMARKS.md (``hmc`` against ``hmc:detail=false``).
    rest_align : bool, optional
        Default: on for models with ``translation="fk"`` (the shipped one).  Rest-pose independence: each tree part's decoded rotation is composed
        with the rotation that turns the target's rest bone onto the source's
        (:meth:`hmc_usd.model.hmc.HMC.rest_alignment`, through the predicted joint points), so
        the target takes the source's *pose* — where its arms, legs and head point — whatever
        rest pose either was delivered in.  Rest differences under 10° are ignored, full from
        25° (``HMCConfig.rest_dead_zone``).  Needs a model with ``translation="fk"``.
    pieces : bool
        Default True.  Piece-aware skinning (:mod:`hmc_usd.geometry.pieces`): a welded piece of
        the target that is small against its part or dominated by one part (a robot plate, a
        bolt, an eye) moves rigidly with one blended transform — an extra handle of the rig —
        instead of stretching between parts.  A one-piece mesh is unchanged.
    fallback : bool
        Default True.  When the source or the target is not humanoid (the model's predicted
        joint tree against a humanoid template, and the mesh's shape: two feet on the ground, the
        head above them; :mod:`hmc_usd.methods.humanoid`), the output is ``nn-transfer``'s and
        ``info`` records ``fallback: "nn-transfer"``, ``fallbackReason`` (who and why) and both
        scores.  The pair's whole decision is :meth:`route` (``info["route"]``).
    builds : bool
        Default: on with the shipped weights, off with another checkpoint (true with another
        checkpoint is refused).  A character that is a build of pieces
        (several welded pieces, none with half its vertices: a robot, armour) gets its skinning
        and joint points from the shipped builds head (``weights/hmc_builds.pt``: the skinning and
        joint heads fine-tuned on rigid multi-piece characters, ``configs/hmc_mix.json``; the pose
        encoders and decoders are the default model's), every other character from the default.
        Both characters of a pair take the same heads: when the source or the target is a build,
        both are skinned and given joint points by the builds head, since FK translations cancel
        only the joint errors the two characters share (``info["heads"]`` says which).  On the
        rigid sets (a smooth source onto a build) ret. 5.26 → 5.21 and 4.89 → 4.60 (seeds 0, 1)
        against the builds head on the build alone.
    rest_head : bool
        Default: on with the shipped weights and ``rest_align``, off otherwise (true with another
        checkpoint is refused).  When re-posing a character into the rest template through the
        default heads' joint points does not converge (their skinning is wrong on a rest far from
        the training one, e.g. arms straight forward), it is tried once more from the joint points
        of the shipped rest head (``weights/hmc_rest.pt``: the skinning and joint heads fine-tuned
        on characters delivered in random rest poses, ``configs/hmc_rest.json``), each re-posing
        skinned by it; the re-posed mesh is then skinned by the default heads, and checked, as
        before.  A character whose first re-posing converges, or that needs none, never meets
        the rest head; builds of pieces neither.
    joint_refinement : bool
        Default: on with the shipped weights (true with another checkpoint is refused).  Every
        level's joint points are corrected by a ridge map from the character's shape (its joint
        points, the thickness of each part about its bone, its width and depth) onto the joint
        errors of the training characters in their own and other tessellations
        (:mod:`hmc_usd.model.joint_refinement`, ``weights/joint_refinement.npz``, fitted by
        ``scripts/fit_joint_refinement.py``); both characters of a pair or neither (not with the
        builds head, not for a character outside the fit's range); ``info["jointRefinement"]``
        says which.
    copy : bool
        Default True.  When the target is (nearly) the source's own surface — its unrigged copy,
        the same surface re-tessellated (:meth:`route`, ``copy_distance`` in
        :data:`~hmc_usd.methods.route.THRESHOLDS`) — it takes the source's own part rig (the
        model retargeting the source onto itself), lifted through each target vertex's exact
        closest source point, plus the source's detail interpolated over the same triangle: the
        source's motion, copied, as nn-transfer copies it (``info["route"]["path"] == "copy"``).
    repose : bool
        Default False: every rest is read as delivered, and the pair's rest alignment alone turns
        the target's rest onto the source's.  True re-poses a character whose rest is far from the
        model's rest template into it before its skinning is predicted (``THRESHOLDS.repose_degrees``,
        :meth:`_canonical`, with the rest head as a second opinion), the previous release's
        behaviour: it wins on the generated rest-pose set (ret. 2.23 against 4.40) but loses on
        the real validation characters (limb agreement 28.1° against 26.0°; proportion variants
        2.03× nn-transfer against 0.70×; BENCHMARKS.md ``## Limb agreement (real characters)``).
    centring : {"feet", "box"}, optional
        Where each character's normalised frame is centred in x and z: on its feet (the default,
        :meth:`~hmc_usd.geometry.normalize.Normalization.fit_standing`: a crossbow in one hand or
        a shield on the arm does not move it off the body) or on its bounding box (the previous
        release).  Between the real library's validation characters the shipped weights' limb
        agreement goes from 32.5° (box) to 28.1° (feet); on the Anny sets ret. is within noise
        (BENCHMARKS.md ``## Limb agreement (real characters)``).
    detail_sigma : float
        Attenuation scale of the detail in unit-height space: a target vertex whose closest
        source point (on its part's faces) is d away gets ``exp(−(d/σ)²)`` of it (0: no attenuation).  0.02,
        chosen on the validation pairs (``benchmarks/detail_val.py``).
    """

    name = "hmc"

    def __init__(self, checkpoint: str | None = None, working_vertices: int | None = None, chunk: int = 32,
                 influences: int = 8, densify=True, translation: str | None = None, root_travel: str | None = None,
                 rotation_sharpness: float | str | None = None, joint_source: str | None = None, detail=True, detail_sigma=0.02,
                 rest_align=None, pieces=True, fallback=True, builds=None, rest_head=None,
                 joint_refinement=None, copy=True, centring=None, repose=False):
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
        template = _rest_template(tuple(cfg.part_parents)) if cfg.part_parents else None
        if template is not None and not cfg.rest_fixed_parts:
            cfg.rest_fixed_parts = torso_parts(template[0].numpy(), cfg.part_parents)
        if rest_align is None:
            cfg.rest_align = cfg.translation == "fk" and bool(cfg.part_parents)
        else:
            cfg.rest_align = _flag(rest_align, "rest_align")
            if cfg.rest_align and cfg.translation != "fk":
                raise BadInputError("hmc: rest_align needs a model with translation='fk'")
        self.checkpoint = checkpoint
        # every character centred on its feet (Normalization.fit_standing) unless told otherwise
        centring = centring or "feet"
        if centring not in ("feet", "box"):
            raise BadInputError(f"hmc: centring must be feet or box, got {centring!r}")
        self._standing = centring == "feet"
        self.working_vertices = int(working_vertices or self.meta.get("working_vertices", 2000))
        self.chunk = int(chunk)
        self.influences = int(influences)
        self.densify = _flag(densify, "densify")
        self.detail = _flag(detail, "detail")
        self.pieces = _flag(pieces, "pieces")
        self.fallback = _flag(fallback, "fallback")
        self.copy = _flag(copy, "copy")
        self.repose = _flag(repose, "repose")
        from ..model.checkpoint import default_sha256, load_head

        # The heads were fine-tuned from the shipped weights: they go with them only (a checkpoint
        # file that is the shipped one counts as the shipped weights).
        shipped = not checkpoint or self.meta.get("sha256") == default_sha256()
        for option, value in (("builds", builds), ("rest_head", rest_head)):
            if value is not None and _flag(value, option) and not shipped:
                raise BadInputError(f"hmc: {option} needs the shipped weights (the head was fine-tuned from "
                                    f"them); with your own checkpoint leave {option} out or set it false")
        self.builds = shipped and (builds is None or _flag(builds, "builds"))
        head = load_head(self.model, "builds") if self.builds else None
        self.builds_model, self.builds_meta = head if head is not None else (None, {})
        if rest_head is not None and _flag(rest_head, "rest_head") and not self.repose:
            raise BadInputError("hmc: rest_head re-poses rests, so it needs repose=true")
        self.rest_head = (shipped and cfg.rest_align and self.repose
                          and (rest_head is None or _flag(rest_head, "rest_head")))
        head = load_head(self.model, "rest") if self.rest_head else None
        self.rest_model, self.rest_meta = head if head is not None else (None, {})
        self.joint_refinement = self.builds_refinement = None
        if joint_refinement is not None and _flag(joint_refinement, "joint_refinement") and not shipped:
            raise BadInputError("hmc: joint_refinement needs the shipped weights (it was fitted on their joint "
                                "points); with your own checkpoint leave joint_refinement out or set it false")
        if shipped and (joint_refinement is None or _flag(joint_refinement, "joint_refinement")):
            from ..model.joint_refinement import load_default_refinement

            parents, weights = self.model.config.part_parents, self.meta.get("sha256")
            self.joint_refinement = load_default_refinement(parents, "default", weights)
            if self.builds_model is not None:
                self.builds_refinement = load_default_refinement(parents, "builds", weights)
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
            "centring": "feet" if self._standing else "box",
            "repose": self.repose,
            "detail": self.detail,
            "detailSigma": self.detail_sigma,
            "pieces": self.pieces,
            "humanoidFallback": self.fallback,
            "copyRoute": self.copy,
            "buildsModelChecksum": self.builds_meta.get("sha256", ""),
            "restModelChecksum": self.rest_meta.get("sha256", ""),
            "jointRefinementChecksum": "+".join(r.meta.get("sha256", "") for r in (self.joint_refinement,
                                                                                 self.builds_refinement) if r),
        }

    def _prepare(self, rest: np.ndarray, faces: np.ndarray):
        """Normalisation, working mesh and packed level tensors of one character
        (:func:`~hmc_usd.model.graph_tensors.prepare_character`)."""
        from ..model.graph_tensors import build_levels, prepare_character

        norm, full, work, _, data = prepare_character(
            rest, faces, levels=self.model.config.levels, working_vertices=self.working_vertices, densify=self.densify,
            ratio=float(self.meta.get("ratio", 0.6)), eps=float(self.meta.get("eps", 0.01)), standing=self._standing)
        return norm, full, work, build_levels([data])

    def _normalization(self, rest: np.ndarray, faces: np.ndarray) -> Normalization:
        """A character's unit-height frame, centred as the weights were trained (``centring``)."""
        return Normalization.fit_standing(rest, faces) if self._standing else Normalization.fit(rest)

    @staticmethod
    def _digest(rest: np.ndarray, faces: np.ndarray) -> str:
        """SHA-256 of a character's rest mesh (its vertices as float64, faces as int64): its cache key."""
        import hashlib

        h = hashlib.sha256()
        for arr in (np.ascontiguousarray(rest, dtype=np.float64), np.ascontiguousarray(faces, dtype=np.int64)):
            h.update(str(arr.shape).encode())
            h.update(arr.tobytes())
        return h.hexdigest()

    def _cached(self, kind: str, rest: np.ndarray, faces: np.ndarray, build, other: str = ""):
        """``build()`` once per character per method instance (a small LRU keyed by its mesh's bytes).

        The frame-independent setup of a character (normalisation, working mesh,
        hierarchy, encoding, its final-rig weights) depends only on its rest mesh and
        this method's settings, so a long-lived instance (a batch worker) pays it once
        per target.  ``other``: the digest (:meth:`_digest`) of a second character the
        value also depends on (a (source, target) pair's detail matching).
        """
        from collections import OrderedDict

        key = (kind, self._digest(rest, faces), other)
        cache = self.__dict__.setdefault("_setup_cache", OrderedDict())
        stats = self.__dict__.setdefault("cache_stats", {})
        hits, misses = stats.get(kind, (0, 0))
        if key in cache:
            cache.move_to_end(key)
            stats[kind] = (hits + 1, misses)
            return cache[key]
        stats[kind] = (hits, misses + 1)
        value = build()
        cache[key] = value
        while len(cache) > self.cache_size:
            cache.popitem(last=False)
        return value

    #: Cached setups kept per instance (:meth:`_cached`): up to six kinds per target
    #: (prepare, encoding, joints, target, rig, refined) and six per source, each of a character
    #: paired with a build again under the builds head (:meth:`_heads`), and one per (source,
    #: target) pair, so a task's 8 targets of one source fit even when the source is a build.
    cache_size = 112

    def _prepared(self, rest, faces):
        """:meth:`_prepare` once per character (cached): shared by its setups and its humanoid score."""
        return self._cached("prepare", rest, faces, lambda: self._prepare(rest, faces))

    def _is_build(self, rest, faces) -> bool:
        """Whether a character is a build of pieces (:func:`_is_build` of its normalised mesh; cached)."""
        return self._cached("build", rest, faces, lambda: _is_build(self._prepared(rest, faces)[1]))

    def _model_for(self, build: bool):
        """The network that skins a character and finds its joints: the builds head for a build."""
        return self.builds_model if build and self.builds_model is not None else self.model

    def _heads(self, rest, faces, build=None) -> bool:
        """Whether the builds head skins this character: ``build``, or (None) whether it is a build;
        False when no builds head is loaded."""
        if self.builds_model is None:
            return False
        return bool(self._is_build(rest, faces) if build is None else build)

    @staticmethod
    def _kind(kind: str, build: bool) -> str:
        """A cache kind of a setup that depends on which heads skinned the character."""
        return f"{kind}:builds" if build else kind

    def _encoded(self, rest, faces, build=None):
        """The model's encoding of a character as delivered (cached; never modified in place);
        ``build``: by the builds head (None: when the character is a build, :meth:`_heads`)."""
        import torch

        build = self._heads(rest, faces, build)

        def encode():
            with torch.no_grad():
                return self._model_for(build).encode(self._prepared(rest, faces)[3])

        return self._cached(self._kind("encoding", build), rest, faces, encode)

    def _source_setup(self, rest, faces, build=None):
        """(norm, full, work, to_work, encoding, G) of a source character (G: :meth:`_canonical`;
        ``build`` as :meth:`_encoded`)."""
        import torch

        from ..geometry.coarsen import map_to_surface

        build = self._heads(rest, faces, build)

        def setup():
            s_norm, s_full, s_work, s_levels = self._prepared(rest, faces)
            # Source poses at working resolution: each working vertex follows its
            # nearest point on the full source surface (displacement transfer).
            to_work, _ = map_to_surface(s_work.mesh.vertices, s_full)
            with torch.no_grad():
                enc, g = self._canonical(copy.copy(self._encoded(rest, faces, build)), build)
            return s_norm, s_full, s_work, to_work, enc, g

        return self._cached(self._kind("source", build), rest, faces, setup)

    def _target_setup(self, rest, faces, build=None):
        """(norm, full, work, encoding, G) of a target character (G: :meth:`_canonical`; ``build``
        as :meth:`_encoded`)."""
        import torch

        build = self._heads(rest, faces, build)

        def setup():
            t_norm, t_full, t_work, t_levels = self._prepared(rest, faces)
            with torch.no_grad():
                enc, g = self._canonical(copy.copy(self._encoded(rest, faces, build)), build)
            return t_norm, t_full, t_work, enc, g

        return self._cached(self._kind("target", build), rest, faces, setup)

    def retarget(self, source_rest, source_faces, source_frames, target_rest, target_faces, progress=None):
        return self.retarget_many(source_rest, source_faces, source_frames, [(target_rest, target_faces)],
                                  progress=progress)[0]

    def _template(self):
        """The humanoid template when it fits this model's part tree, else None (loaded once)."""
        from .humanoid import load_template

        if "_humanoid_template" not in self.__dict__:
            t = load_template()
            fits = [int(p) for p in self.model.config.part_parents] == list(t["part_parents"])
            self._humanoid_template = t if fits else None
        return self._humanoid_template

    def _copy_distance(self, source_rest, source_faces, target_rest, target_faces):
        """How far the target is from being the source's own surface (cached per pair): the
        ``copy_quantile`` of the target vertices' distances to the source surface, both normalised to
        unit height (every target vertex on the source surface: copying the source's motion there is
        exactly right, whatever the tessellation); None when their normalised bounding boxes already
        differ by more than ``copy_extent`` on an axis (not measured)."""
        def build():
            from ..geometry.proximity import closest_points

            xs = Normalization.fit(source_rest).apply(source_rest)
            xt = Normalization.fit(target_rest).apply(target_rest)
            if np.abs(np.ptp(xs, axis=0) - np.ptp(xt, axis=0)).max() > THRESHOLDS.copy_extent:
                return None
            return float(np.quantile(closest_points(xs, source_faces, xt)[3], THRESHOLDS.copy_quantile))

        return self._cached("copy-distance", target_rest, target_faces, build,
                            other=self._digest(source_rest, source_faces))

    def route(self, source_rest, source_faces, target_rest, target_faces) -> Route:
        """Which path this pair takes and why (:mod:`hmc_usd.methods.route`): the one place ``hmc`` decides.

        In order: ``copy`` when the target is the source's own surface (``copy`` on); ``nn-transfer``
        when ``fallback`` is on and the source or the target is not humanoid; else ``hmc``, with the
        heads the pair takes, each rest as the rest alignment read it and the joint refinement's
        verdict.  Every threshold is in :data:`~hmc_usd.methods.route.THRESHOLDS`.  The setups the
        decision computes are cached: the retarget that follows reuses them.
        """
        t = THRESHOLDS
        dist = self._copy_distance(source_rest, source_faces, target_rest, target_faces) if self.copy else None
        if dist is not None and dist <= t.copy_distance:
            return Route("copy", f"the target is the source's own surface (distance {dist:.4f} <= {t.copy_distance})",
                         heads="none (copy)", copy_distance=dist)
        scores, check = None, ""
        if self.fallback:
            template = self._template()
            if template is None:
                check = "skipped: the model's part tree is not the template's"
            else:
                from .humanoid import humanoid_score

                scores = {"source": humanoid_score(self, source_rest, source_faces, template),
                          "target": humanoid_score(self, target_rest, target_faces, template)}
                bad = [k for k, v in scores.items() if not v["humanoid"]]
                if bad:
                    why = "; ".join(f"{k} not humanoid ({scores[k]['why']})" for k in bad)
                    return Route("nn-transfer", why, heads="none (nn-transfer)", fallback="nn-transfer",
                                 humanoid=scores, copy_distance=dist)
        build = self._heads(source_rest, source_faces) or self._heads(target_rest, target_faces)
        src = self._source_setup(source_rest, source_faces, build)[4]
        tgt = self._target_setup(target_rest, target_faces, build)[3]
        note = self._refinement_note(source_rest, source_faces, src, target_rest, target_faces, tgt, build)
        reason = "both humanoid" if scores else ("humanoid check off" if not self.fallback else "humanoid check " + check)
        heads = "builds head" if build else "default heads"
        if build:
            reason += "; " + ("the source" if self._heads(source_rest, source_faces) else "the target") + " is a build"
        return Route("hmc", reason, heads=heads, source_rest=_rest_note(src), target_rest=_rest_note(tgt),
                     refinement=note, humanoid=scores, humanoid_check=check, copy_distance=dist)

    def _route_info(self, route: Route) -> dict:
        """The ``info`` keys a route sets (those the CLI reads kept as they were), ``route`` included."""
        info = {"route": route.as_info(), "heads": route.heads}
        if route.path == "hmc":
            info.update(sourceRest=route.source_rest, targetRest=route.target_rest, jointRefinement=route.refinement)
        if self.fallback:
            info["fallback"] = route.fallback
            if route.fallback != "none":
                info["fallbackReason"] = route.reason
            if route.humanoid is not None:
                info["humanoidScore"] = {k: round(v["score"], 4) for k, v in route.humanoid.items()}
                info["humanoidShape"] = {k: {"feet": v["feet"], "stack": v["stack"]} for k, v in route.humanoid.items()}
                info["humanoidThreshold"] = route.humanoid["source"]["threshold"]
            if route.humanoid_check:
                info["humanoidCheck"] = route.humanoid_check
        return info

    def retarget_many(self, source_rest, source_faces, source_frames, targets, progress=None):
        """One motion onto several targets, each by its pair's :meth:`route`: ``copy`` (the source's own
        rig and detail through each target vertex's closest source point), ``nn-transfer`` (a
        non-humanoid with ``fallback`` on) or ``hmc`` (:meth:`_retarget_many`)."""
        targets = list(targets)
        t0 = time.perf_counter()
        routes = [self.route(source_rest, source_faces, rest, faces) for rest, faces in targets]
        decided = time.perf_counter() - t0
        ids = {p: [i for i, r in enumerate(routes) if r.path == p] for p in PATHS}
        outs = [None] * len(targets)
        stages = [p for p in ("copy", "hmc") if ids[p]]  # progress: one after the other

        def report(stage):
            if not progress or len(stages) < 2:
                return progress
            return lambda done, total: progress(stage * total + done, len(stages) * total)

        if ids["copy"]:
            for i, out in zip(ids["copy"], self._retarget_copies(source_rest, source_faces, source_frames,
                                                                 [targets[i] for i in ids["copy"]],
                                                                 report(stages.index("copy")))):
                outs[i] = out
        if ids["hmc"]:
            for i, out in zip(ids["hmc"], self._retarget_many(source_rest, source_faces, source_frames,
                                                              [targets[i] for i in ids["hmc"]],
                                                              [routes[i] for i in ids["hmc"]],
                                                              report(stages.index("hmc")))):
                outs[i] = out
        for i in ids["nn-transfer"]:
            from .nn_transfer import NNTransfer

            rest, faces = targets[i]
            outs[i] = NNTransfer().retarget(source_rest, source_faces, source_frames, rest, faces, progress)
        for out, route in zip(outs, routes):
            out.info.update(self._route_info(route))
            timings = out.info.setdefault("timings", {})
            if route.path != "nn-transfer":
                timings["setup"] = timings.get("setup", 0.0) + decided
            timings["route"] = decided
        return outs

    def _retarget_many(self, source_rest, source_faces, source_frames, targets, routes, progress=None):
        """One motion onto several targets of the ``hmc`` path; the source's work is done once per heads.

        Both characters of a pair take the same heads (the route's: the builds head when either is
        a build): the targets are grouped by them, and within a group the source's
        setup and, per chunk of frames, its pose codes (``HMC.source_work``) and its
        self-retarget (detail) are shared; each target's output is the one :meth:`retarget`
        gives for it alone.  ``progress(done, total)`` counts frames (all targets of a group
        advance together; the groups one after another).
        """
        targets = list(targets)
        heads = [r.heads == "builds head" for r in routes]
        groups = [b for b in (False, True) if b in heads]
        outs = [None] * len(targets)
        for g, build in enumerate(groups):
            ids = [i for i, b in enumerate(heads) if b == build]
            report = None
            if progress:
                def report(done, total, _g=g):
                    progress(_g * total + done, len(groups) * total)
            for i, out in zip(ids, self._retarget_group(source_rest, source_faces, source_frames,
                                                        [targets[i] for i in ids], build, report,
                                                        [routes[i] for i in ids])):
                outs[i] = out
        return outs

    def _retarget_copies(self, source_rest, source_faces, source_frames, targets, progress=None):
        """Targets on the ``copy`` path: each the source's own surface (:meth:`route`).

        The source is retargeted onto itself by its own heads (its part rig, what the detail is
        measured against); each target vertex takes, through its exact closest point on the source
        surface (barycentric on the closest face), the interpolated rig weights of the source and the
        source's detail: ``points = LBS(target, A W_S, M_S) + R̄ Σ b d_S``, the source's motion at that
        point up to the triangle's second-order term.  The output is an LBS rig plus detail as on
        the ``hmc`` path (``--rig`` writes the rig); no piece plan (the source's pieces move as the
        source's do).  ``progress(done, total)`` counts frames."""
        import torch

        from ..geometry.detail import DetailTransfer
        from ..geometry.mesh import TriMesh
        from ..geometry.proximity import barycentric_matrix, closest_points, split_vertex_repick

        build = self._heads(source_rest, source_faces)
        frames = np.asarray(source_frames, dtype=np.float64)
        t_count = len(frames)
        t0 = time.perf_counter()
        s_norm, s_full, s_work, to_work, src, g_src = self._source_setup(source_rest, source_faces, build)
        src_w, _ = self._source_rig(source_rest, source_faces, s_work, src, build)
        chunks = []
        with torch.no_grad():
            align = self.model.pair_alignment(src, src)
            t1 = time.perf_counter()
            for start in range(0, t_count, self.chunk):
                block = s_norm.apply(frames[start:start + self.chunk])
                disp = np.stack([to_work @ (f - s_full.vertices) for f in block])
                pose = torch.as_tensor(s_work.mesh.vertices[None] + disp, dtype=torch.float32)
                m = self.model.retarget(src, pose, src, work=self.model.source_work(src, pose), align=align,
                                        vertices=False).final_handles()[1]
                chunks.append(_from_rest(m, g_src).double().numpy())
                if progress:
                    progress(min(start + self.chunk, t_count), t_count)
        t2 = time.perf_counter()
        ch = np.concatenate(chunks)  # (T, H, 4, 4), the source's normalised frame
        outs = []
        for rest, faces in targets:
            t_norm = self._normalization(rest, faces)
            xt = t_norm.apply(rest)
            face, bary, _, dist = closest_points(s_full.vertices, s_full.faces, xt)
            # a corner split into coincident copies (hard edges) may move apart: the copy facing the
            # target vertex's way
            face, bary = split_vertex_repick(face, bary, s_full.vertices, s_full.faces,
                                             TriMesh(xt, np.asarray(faces, np.int64)).vertex_normals)
            lift = barycentric_matrix(face, bary, s_full.faces, len(s_full.vertices))
            weights = top_k_rows(lift @ src_w, self.influences)
            info = self.describe()
            detail = None
            if self.detail:
                corners = s_full.faces[face]
                rows, index = np.unique(corners.ravel(), return_inverse=True)
                local = self._source_detail(s_full, frames, s_norm, src_w, ch, rows)
                gain = np.exp(-(dist / self.detail_sigma) ** 2) if self.detail_sigma > 0 else np.ones(len(dist))
                detail = DetailTransfer(local, index.reshape(-1, 3), gain, weights, ch, t_norm.scale,
                                        distance=dist, barycentric=bary)
                info["detailMax"] = detail.magnitude()
            info["timings"] = {"setup": t1 - t0, "frames": t2 - t1, "rig": time.perf_counter() - t2}
            outs.append(MethodOutput(None, np.asarray(weights.todense(), dtype=np.float32),
                                     t_norm.invert_transforms(ch), info,
                                     rest_vertices=np.asarray(rest, dtype=np.float64), detail=detail))
        return outs

    def _retarget_group(self, source_rest, source_faces, source_frames, targets, build, progress=None, routes=None):
        """:meth:`_retarget_many` for targets whose pairs all take the same heads (``build``), each as its
        ``route`` says (None: :meth:`route`'s)."""
        import torch

        frames = np.asarray(source_frames, dtype=np.float64)
        t_count = len(frames)
        t0 = time.perf_counter()
        s_norm, s_full, s_work, to_work, src, g_src = self._source_setup(source_rest, source_faces, build)
        setups = [self._target_setup(rest, faces, build) for rest, faces in targets]
        work_rest = s_work.mesh.vertices
        if routes is None:
            routes = [self.route(source_rest, source_faces, rest, faces) for rest, faces in targets]
        # each pair's two encodings: both with refined joint points (the route says so), or both as
        # the heads give them
        pairs = [self._pair_encodings(source_rest, source_faces, src, rest, faces, setup[3], build, route)
                 for (rest, faces), setup, route in zip(targets, setups, routes)]

        weights = [None] * len(targets)
        chunks = [[] for _ in targets]  # per target, per chunk of frames: the target's rig
        src_chunks = []  # per chunk (detail): the source's own rig
        with torch.no_grad():
            aligns = [self.model.pair_alignment(s, t) for s, t in pairs]  # rests only: once
            self_align = self.model.pair_alignment(src, src) if self.detail else None
            t1 = time.perf_counter()
            for start in range(0, t_count, self.chunk):
                block = s_norm.apply(frames[start:start + self.chunk])
                disp = np.stack([to_work @ (f - s_full.vertices) for f in block])
                pose = torch.as_tensor(work_rest[None] + disp, dtype=torch.float32)
                work = self.model.source_work(src, pose)
                for i, (_, _, _, _, g_tgt) in enumerate(setups):
                    w, m = self.model.retarget(pairs[i][0], pose, pairs[i][1], work=work, align=aligns[i],
                                               vertices=False).final_handles()
                    if weights[i] is None:
                        weights[i] = w.double().numpy()
                    chunks[i].append(_from_rest(m, g_tgt).double().numpy())
                if self.detail:
                    # the source onto itself: its own part rig, whose misses are the detail
                    m_src = self.model.retarget(src, pose, src, work=work, align=self_align,
                                                vertices=False).final_handles()[1]
                    src_chunks.append(_from_rest(m_src, g_src).double().numpy())
                if progress:
                    progress(min(start + self.chunk, t_count), t_count)
        t2 = time.perf_counter()
        src_all = np.concatenate(src_chunks) if self.detail else None
        rigs = [self._target_rig(rest, faces, t_work, w, build)
                for (rest, faces), (_, _, t_work, _, _), w in zip(targets, setups, weights)]
        local = None
        if self.detail:
            # the source's side of the detail (its frames against its own rig) once for every
            # target: over the union of the source vertices the targets take detail from
            src_rig = self._source_rig(source_rest, source_faces, s_work, src, build)
            s_key = self._digest(source_rest, source_faces)
            matches = [self._detail_match(rest, faces, s_key, s_full, src_rig, t_full, rig, build)
                       for (rest, faces), (_, t_full, _, _, _), rig in zip(targets, setups, rigs)]
            union = np.unique(np.concatenate([m[0] for m in matches])) if matches else np.zeros(0, np.int64)
            local = self._source_detail(s_full, frames, s_norm, src_rig[0], src_all, union)
        outs = []
        for k, ((rest, faces), (t_norm, t_full, t_work, _, _), ch, rig) in enumerate(zip(targets, setups, chunks, rigs)):
            full_weights, plan, _ = rig
            ch = np.concatenate(ch)  # (T, H, 4, 4) in the normalised frame
            transforms = t_norm.invert_transforms(ch)
            info = self.describe()
            info["sourceRest"], info["targetRest"] = _rest_note(src), _rest_note(setups[k][3])
            info["jointRefinement"] = routes[k].refinement
            rig_weights = full_weights
            if self.pieces:
                from ..geometry.pieces import apply_plan

                rig_weights, transforms = apply_plan(full_weights, transforms, plan)
                info["rigidPieces"] = int(len(plan.rigid))
            part_weights = np.asarray(rig_weights.todense(), dtype=np.float32)
            detail = None
            if self.detail:
                from ..geometry.detail import DetailTransfer

                rows, full_index, bary, gain, dist = matches[k]
                own = local[np.searchsorted(union, rows)] if len(rows) else local[:0]
                detail = DetailTransfer(own, full_index, gain, full_weights, ch, t_norm.scale,
                                        distance=dist, barycentric=bary)
                info["detailMax"] = detail.magnitude()
            info["timings"] = {"setup": t1 - t0, "frames": t2 - t1, "rig": time.perf_counter() - t2}
            # An exact rig on the full-resolution target: the points are
            # lbs(target_rest, part_weights, transforms), skinned on demand (streamed).
            outs.append(MethodOutput(None, part_weights, transforms, info,
                                     rest_vertices=np.asarray(rest, dtype=np.float64), detail=detail))
        return outs

    def _refined(self, rest, faces, enc, build: bool):
        """(encoding with refined joint points or None, why not: "" when refined) of a character (cached).

        ``enc`` must be the character's own setup encoding under these heads (``_source_setup`` /
        ``_target_setup``, which agree): the cache is keyed by the mesh and the heads, not by ``enc``.

        Every level's joint points move by the refinement's corrections
        (:class:`~hmc_usd.model.joint_refinement.JointRefinement`).  The root height, whose ratio
        between the two characters scales the root travel, stays the default heads': in a ratio
        their shared error cancels, as it does in FK (remesh seeds 0 / 1, before the range checks:
        refining it too scored 1.44 / 1.75 against 1.42 / 1.74).  With the builds head (a smooth
        character and a build, whose heights the head gets wrong in different ways) it moves by as
        much as the coarsest level's root joint rose (rigid seeds 0 / 1, the first fit with the range checks:
        4.81 / 4.21 against 4.53 / 4.25)."""
        def build_():
            import torch

            from ..model.joint_refinement import encoding_descriptor

            ref = self.builds_refinement if build else self.joint_refinement
            # fitted on characters delivered in the training rest: not for a re-posed one (its
            # re-posed mesh's joint points are not a delivered rest's), nor for one in another rest
            if enc.reposed:
                return None, "was re-posed"
            if not enc.rest_reliable or self._rest_degrees(enc) > ref.max_rest_degrees:
                return None, "is in another rest"
            d = encoding_descriptor(enc, self.model.config.part_parents)
            levels = [k for k, j in enumerate(enc.joints) if j is not None]
            if not ref.fits(d) or len(levels) != len(ref.coef):
                return None, "is outside its range"
            corr = ref.corrections(d)
            joints = list(enc.joints)
            for c, k in zip(corr, levels):
                joints[k] = enc.joints[k] + torch.as_tensor(c, dtype=enc.joints[k].dtype)[None]
            out = copy.copy(enc)
            out.joints = joints
            if build:
                out.root_height = (enc.root_height + float(corr[-1][self.model._root(), 1])).clamp_min(1e-3)
            return out, ""

        return self._cached(self._kind("refined", build), rest, faces, build_)

    def _rest_degrees(self, enc) -> float:
        """The largest angle (degrees) between a tree part's rest and the rest template's, through the
        encoding's coarsest joint points (no dead zone; the torso parts as ``rest_align`` leaves
        them; 0 without a template)."""
        import torch

        cfg = self.model.config
        template = _rest_template(tuple(cfg.part_parents)) if cfg.part_parents else None
        joints = [j for j in (enc.joints or []) if j is not None]
        if template is None or not joints:
            return 0.0
        with torch.no_grad():
            return _off_template(template, joints[-1], cfg, tuple(cfg.rest_fixed_parts) + tuple(enc.align_fixed))[1]

    def _refinement_note(self, source_rest, source_faces, src, target_rest, target_faces, tgt, build) -> str:
        """A pair's joint refinement verdict (its route's ``refinement``, ``info["jointRefinement"]``).

        FK translations cancel the joint errors two characters share; refined joint points share
        little (the refinement takes the heads' common error away as well), so a pair is refined on
        both sides or on neither: neither when ``joint_refinement`` is off, or when either character
        is outside the fit's range: re-posed, delivered in a rest further from the template than
        any fitted on, or of a shape the map would extrapolate (:meth:`JointRefinement.fits`: a
        creature, a rig of other proportions).  A pair that takes the builds head is refined by
        the builds head's refinement (fitted on its joint points), when one is installed.
        ``src`` / ``tgt``: the characters' setup encodings under the pair's heads."""
        if self.joint_refinement is None:
            return "off"
        if build and self.builds_refinement is None:
            return "not used: builds head"
        s_ref, s_why = self._refined(source_rest, source_faces, src, build)
        t_ref, t_why = self._refined(target_rest, target_faces, tgt, build)
        if s_ref is None or t_ref is None:
            who, why = ("source", s_why) if s_ref is None else ("target", t_why)
            return f"not used: the {who} {why}"
        return "refined"

    def _pair_encodings(self, source_rest, source_faces, src, target_rest, target_faces, tgt, build, route):
        """A pair's (source, target) encodings: refined on both sides when its ``route`` says so."""
        if route.refinement != "refined":
            return src, tgt
        return (self._refined(source_rest, source_faces, src, build)[0],
                self._refined(target_rest, target_faces, tgt, build)[0])

    def _target_rig(self, rest, faces, t_work, w, heads: bool = False):
        """(full_weights, plan, dominant) of a target (cached): its final rig's frame-independent part.

        ``w`` (working mesh, H) float64: the level-0 handle weights of its encoding (they depend on
        nothing else); ``full_weights`` their top-``influences`` lift to the full mesh (CSR),
        ``plan`` its rigid pieces (``pieces``), ``dominant`` each vertex's part (``detail``).
        Never modified in place by their users (a cached value is shared by every job onto the target).
        ``heads``: whether the builds head skinned the target (part of the cache key, as for each
        per-character setup that follows from the encoding).
        """
        def build():
            from ..geometry.detail import dominant_parts
            from ..geometry.pieces import plan_pieces, tie_short_edges

            full_weights = top_k_rows(tie_short_edges(rest, faces, t_work.lift @ w), self.influences)
            parts = self.model.config.parts
            plan = plan_pieces(rest, faces, full_weights, parts) if self.pieces else None
            dominant = dominant_parts(full_weights, parts) if self.detail else None
            return full_weights, plan, dominant

        return self._cached(self._kind("rig", heads), rest, faces, build)

    def _source_rig(self, rest, faces, s_work, src, heads: bool = False):
        """(weights, dominant) of a source's own rig (cached): its encoding's handle weights lifted to the
        full mesh, top-``influences`` (CSR), and each vertex's part."""
        def build():
            from ..geometry.detail import dominant_parts

            src_w = top_k_rows(s_work.lift @ src.handle_weights[0].double().numpy(), self.influences)
            return src_w, dominant_parts(src_w, self.model.config.parts)

        return self._cached(self._kind("source-rig", heads), rest, faces, build)

    def _detail_match(self, rest, faces, source_key, s_full, src_rig, t_full, rig, heads: bool = False):
        """(rows, index, barycentric, gain, distance) of a (source, target) pair's detail (cached per pair).

        Each target vertex's exact closest point on the source surface among its part's faces
        (:func:`~hmc_usd.geometry.detail.surface_correspondence`, both in unit-height space): the
        three source vertices of its face and its barycentric weights there, and its attenuation
        ``exp(−(d/σ)²)`` (0 on a rigid piece, and below ``detail_min_gain``); ``rows`` are the source vertices
        some target vertex takes detail from (sorted) and ``index`` (V_t, 3) each target vertex's
        three rows among them.
        """
        def build():
            from ..geometry.detail import surface_correspondence

            _, plan, t_dominant = rig
            corners, bary, dist = surface_correspondence(t_full.vertices, t_dominant, s_full.vertices,
                                                         s_full.faces, src_rig[1])
            gain = np.exp(-(dist / self.detail_sigma) ** 2) if self.detail_sigma > 0 else np.ones(len(dist))
            if plan is not None:
                gain = np.where(plan.rigid_vertices, 0.0, gain)  # a rigid piece takes no per-vertex detail
            # Only the source vertices some target vertex takes detail from (most, across
            # characters of other shapes, get none).
            keep = gain > THRESHOLDS.detail_min_gain
            rows, index = np.unique(corners[keep].ravel(), return_inverse=True)
            full_index = np.zeros(corners.shape, dtype=np.int64)
            full_index[keep] = index.reshape(-1, 3)
            gain = np.where(keep, gain, 0.0)  # DetailTransfer skips vertices of gain 0
            return rows, full_index, bary, gain, dist

        return self._cached(self._kind("detail-match", heads), rest, faces, build, other=source_key)

    def _source_detail(self, s_full, frames, s_norm, src_w, src_transforms, rows):
        """:class:`~hmc_usd.geometry.detail.SourceDetail` of source vertices ``rows``: (R, T, 3) float32.

        What the source's own part rig misses, a chunk of frames at a time: the held detail is
        (used vertices, T, 3) float32, never a float64 copy of every frame.  Row by row the same
        values whichever other rows are asked for (every step is per vertex), so the targets of one
        source share one pass over the union of their rows.
        """
        from ..geometry.detail import SourceDetail

        local = np.empty((len(rows), len(frames), 3), dtype=np.float32)
        if not len(rows):
            return local
        detail = SourceDetail(s_full.vertices, src_w, rows)  # its skinning and blend set up once
        for a in range(0, len(frames), self.chunk):
            b = min(a + self.chunk, len(frames))
            local[:, a:b] = detail(s_norm.apply(frames[a:b]), src_transforms[a:b])
        return local

    def _canonical(self, enc, build: bool = False):
        """``rest_align``: a character delivered in a rest far from the training one (beyond
        ``THRESHOLDS.repose_degrees`` on some part) is re-posed into the model's rest template and encoded
        again there (:meth:`hmc_usd.model.hmc.HMC.repose_rest`), so its skinning and joint points
        are predicted on a pose the network was trained on.  The re-posing starts from the joint
        points of the character's heads (the default or the builds head); when it does not
        converge, once more from the rest head's (``rest_head``).  Returns ``(encoding, G)``; G
        (1, P, 4, 4) maps the delivered rest onto the re-posed one (None when not re-posed).
        ``encoding.reposed`` says which heads told the rest (:func:`_rest_note`).  ``build``: the
        character's pair takes the builds head (:meth:`_heads`), and the rules for builds below
        (mirror limbs, legs as delivered, no rest head) hold for it, a build or not: that is how
        the figures of the rigid sets were measured."""
        import torch

        from ..model.kinematics import matrix_axis_angle, rest_alignment

        cfg = self.model.config
        model = self._model_for(build)
        template = _rest_template(tuple(cfg.part_parents)) if cfg.rest_align else None
        if template is None:
            return enc, None
        lo, hi = (math.radians(float(x)) for x in cfg.rest_dead_zone)
        fixed = tuple(cfg.rest_fixed_parts)
        if build:
            # a build of pieces (boxes, plates): the network's joint points on it are rough, so a
            # limb is trusted to tell its rest only where its mirror limb tells the same
            j0 = model.joints_on(enc.levels, enc)
            d0 = rest_alignment(template.expand_as(j0).to(j0.dtype), j0, cfg.part_parents,
                                min_length=cfg.rest_min_bone, fixed=fixed)
            theta = np.degrees(matrix_axis_angle(d0)[1][0].numpy())
            odd = [j for j, k in _mirror_parts(template[0].numpy()) if abs(theta[j] - theta[k]) > THRESHOLDS.mirror_degrees]
            # and its legs are left as delivered: on boxes the hip joints come out wide on both sides
            odd = sorted(set(odd) | set(_down_parts(template[0].numpy(), cfg.part_parents)))
            fixed = tuple(sorted(set(fixed) | set(odd)))
            enc.align_fixed = tuple(odd)

        if not self.repose:  # each rest as delivered: the pair's rest alignment alone tells them apart
            return enc, None

        def off_template(joints):
            return _off_template(template, joints, cfg, fixed, (lo, hi))

        def repose(head):
            """``repose_steps`` re-posings of the delivered rest through ``head``'s joint points, each
            from the skinning ``head`` predicts on the last one; the result encoded by the
            character's own heads.  Returns (encoding, G, residual°: the template's distance from
            the re-posed mesh's joint points, own heads), or None when ``head`` finds no part
            of the delivered rest ``repose_degrees`` off the template."""
            levels, g = enc.levels, None
            cur = enc if head is model else head.encode(levels, codes=False)
            for step in range(THRESHOLDS.repose_steps):
                # the delivered rest's joints under the latest skinning (predicted on the latest re-posing)
                joints = head.joints_on(levels, cur)
                d, angle = off_template(joints)
                if step == 0 and angle < THRESHOLDS.repose_degrees:
                    return None
                cur, g = head.repose_rest(levels, cur, joints, d, codes=False)  # codes once accepted
            if head is not model:
                cur = model.encode(cur.levels, codes=False)
            return cur, g, off_template(model.joints_on(cur.levels, cur))[1]

        first = off_template(model.joints_on(enc.levels, enc))[1]
        if first < THRESHOLDS.repose_degrees:
            return enc, None
        tries = [(model, "builds head" if model is self.builds_model else "default heads")]
        if self.rest_model is not None and not build:
            # the rest head, when the default heads' joint points do not bring the rest home
            tries.append((self.rest_model, "rest head"))
        for head, label in tries:
            got = repose(head)
            if got is None:  # the rest head finds the delivered rest in the template's: no second opinion
                break
            cur, g, residual = got
            # Accept the re-posing when the network, looking at the re-posed mesh, finds it in the
            # template's rest; otherwise its joint points did not tell a rest pose (a boxy build, a
            # creature): keep the delivered encoding and leave the pair's rests alone.
            if residual < min(THRESHOLDS.repose_degrees, THRESHOLDS.repose_converged * first):
                cur.align_fixed = enc.align_fixed
                cur.reposed = label
                return model.with_codes(cur), g
        enc.rest_reliable = False
        return enc, None
