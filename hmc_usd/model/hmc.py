"""The HMC network: K+1 retargeting layers, coarsest first, hierarchical refinement (paper §3.3).

- Levels: k = 0 is the finest (working) mesh, k = K the coarsest; each has its own :class:`RetargetLayer`.
- Refinement (``refine=True``, eqs. 8–9): level k is one LBS of the handles ``[J^(k), J^(k+1..K)]``
  with weights ``[(1 − r) W^(k), r · A_inv^(k) W^(k+1..K)]`` (r = 0.6): level 0 is an exact LBS rig.
  Ablations share the code path: ``levels=0``, ``hr=False``, ``refine=False`` (w/o var is a loss setting).
- Part translations (our addition): ``translation="fk"`` adds FK(target joints) − FK(source joints) over
  ``part_parents`` with the same rotations; ``root_travel="hip"`` scales root travel by the ratio of the
  roots' heights above each mesh's lowest point (clamped to [0.5, 2]).
- Joint regressor (``joint_regressor=True``): a zero-initialised per-vertex head reweights each joint
  point's overlap estimate (:func:`~hmc_usd.model.kinematics.joint_points`), the points FK runs through.
- Rest alignment (``rest_align``): per-part world rotations turn the target's rest onto the source's
  (:meth:`HMC.rest_alignment`), so the two may be delivered in other rest poses.

How each setting was chosen and what it measures: ``hmc_usd/model/weights/MODEL_CARD.md`` (the
training recipe) and BENCHMARKS.md (## Training, ## Error decomposition, ## Quality).

Usage (target-side work once, per-frame work batched)::

    model = HMC(HMCConfig())
    tgt = model.encode(target_levels)            # skinning, rest codes, handle weights
    src = model.encode(source_levels)            # same networks on the source rest mesh
    out = model.retarget(src, poses, tgt)        # poses (T, N0_src, 3) or one per level
    w, m = out.final_handles()                   # (N0, P(K+1)), (T, P(K+1), 4, 4)

Training batches several pairs by packing characters (graph_tensors.build_levels):
source and target packs must list the pairs in the same order (segment s of
the source drives segment s of the target).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields
from typing import Sequence

import torch
from torch import nn

from .graph_tensors import GraphLevel
from .kinematics import check_parents, forward_kinematics, joint_points, pivot_displacement, rest_alignment
from .lbs import lbs
from .part_transforms import compose
from .retarget_layer import RetargetLayer


def config_from_dict(cls, d: dict, what: str, tuples=()):
    """Build dataclass ``cls`` from a JSON dict: unknown keys refused, list fields ``tuples`` made tuples."""
    unknown = set(d) - {f.name for f in fields(cls)}
    if unknown:
        raise ValueError(f"unknown {what} config keys: {sorted(unknown)}")
    return cls(**{k: tuple(v) if k in tuples else v for k, v in d.items()})


@dataclass
class HMCConfig:
    """Model hyper-parameters (stored in checkpoints as a dict).

    levels : K, the number of extra coarse levels (0 = single level).
    parts : P handles per level.  code_dim : part code size D.
    widths : graph-conv widths of every GCN stack.  hidden : per-vertex MLP width.
    r : refinement blend (weight of the coarser handles).
    hr, refine : ablation switches (see module docstring).
    source_residual : feed and compose on the measured source part motion.
    root_travel : "copy" (source displacements as they are) or "hip" (root travel scaled by the
        roots' heights; see the module docstring).
    translation : "decoder" (the decoders' translations) or "fk" (forward kinematics over part_parents).
    source_fit : how the source part motion is measured: "kabsch" (per part) or "lbs" (joint LBS fit).
    part_parents : parent part of each of the first J parts (-1 for a root), for "fk" and "hip".
    joint_source : whose joint points every level's FK uses: "own" (each level its own estimate)
        or "coarsest" (the coarsest level's, for every level; see the module docstring).
    rest_align : turn the target's rest onto the source's through the joint points before FK
        (:meth:`HMC.rest_alignment`), so the two characters may be delivered in other rest poses.
    rest_dead_zone : (lo, hi) degrees: rest differences below lo are kept, above hi removed fully.
    rest_min_bone : bones shorter than this (unit height) do not steer the alignment.
    rest_fixed_parts : tree parts the alignment leaves alone (the torso: see HMCMethod).
    geodesic : the skinning and joint heads also read each vertex's graph-geodesic place on the body
        (:mod:`hmc_usd.geometry.geodesic`), which does not move with proportions or the rest pose.
    """

    levels: int = 1
    parts: int = 40
    code_dim: int = 128
    # Narrower than SfPT's 64/128/256 stack: ~2× faster training steps on a 2-core CPU
    # (BENCHMARKS.md "HMC model step"); P, D and r are the paper's.
    widths: tuple = (32, 64, 64)
    hidden: int = 128
    decoder_hidden: int = 256
    part_embed: int = 16
    r: float = 0.6
    hr: bool = True
    refine: bool = True
    source_residual: bool = True
    root_travel: str = "copy"
    translation: str = "decoder"
    source_fit: str = "kabsch"
    part_parents: tuple = ()
    rotation_sharpness: float = 1.0
    joint_regressor: bool = False
    joint_source: str = "own"
    rest_align: bool = False
    rest_dead_zone: tuple = (10.0, 25.0)
    rest_min_bone: float = 0.08
    rest_fixed_parts: tuple = ()
    geodesic: bool = False

    def to_dict(self) -> dict:
        d = asdict(self)
        d["widths"] = list(self.widths)
        d["part_parents"] = [int(p) for p in self.part_parents]
        d["rest_dead_zone"] = [float(x) for x in self.rest_dead_zone]
        d["rest_fixed_parts"] = [int(x) for x in self.rest_fixed_parts]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "HMCConfig":
        return config_from_dict(cls, d, "HMC", ("widths", "part_parents", "rest_dead_zone", "rest_fixed_parts"))


#: Model settings that carry no weights: a checkpoint trained with other values still fits.
WEIGHTLESS = ("root_travel", "translation", "part_parents", "source_fit", "rotation_sharpness", "joint_source",
              "rest_align", "rest_dead_zone", "rest_min_bone", "rest_fixed_parts")


def weightless_fields(config: dict) -> tuple:
    """The :data:`WEIGHTLESS` settings a stored config may change: with a trained joint head the
    part tree is no longer one of them (it sizes, and names the columns of, the head's output)."""
    return tuple(k for k in WEIGHTLESS if not (k == "part_parents" and config.get("joint_regressor")))


def parse_weightless(items) -> dict:
    """``["KEY=VALUE", ...]`` → overrides; values as JSON (numbers, lists) or text (the ``--set`` option of
    ``scripts/ship_model.py`` and ``benchmarks/val_settings.py``).

    Raises ValueError for a key outside :data:`WEIGHTLESS` or an item without ``=``.
    """
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in WEIGHTLESS:
            raise ValueError(f"{item!r}: expected KEY=VALUE with a weightless KEY ({', '.join(WEIGHTLESS)})")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


@dataclass
class CharacterEncoding:
    """Rest-pose work for one (packed) character, reusable across frames and roles.

    levels : list[GraphLevel], finest first.
    weights : per active level, W^(k) (N_k, P) (None for levels without a layer, hr=False).
    rest_codes : per active level, (1, S, P, D).
    centroids : per active level, rest part centroids (S, P, 3).
    handle_weights : per level, the weights of the LBS that produces the level's
        output handles (N_k, H_k) — see HMC.encode.
    root_height : (S,) rest height of the root (its joint point with a part tree, else part 0's
        centroid; coarsest level) above the segment's lowest vertex, detached.
    joints : per active level, rest joint points (S, J, 3) of the part tree, or None.
    rest_reliable : False when the joint points are not trusted to tell the rest pose (a re-posing
        into the rest template did not converge): ``rest_align`` then leaves the pair alone.
    align_fixed : tree parts whose joint points are not trusted to tell their rest direction:
        ``rest_align`` leaves them alone for any pair this character is in.
    reposed : set by the caller that re-posed the character into another rest
        (:meth:`HMC.repose_rest`): what told the rest (a label for provenance); "" when not re-posed.
    """

    levels: list
    weights: list
    rest_codes: list
    centroids: list
    handle_weights: list
    root_height: torch.Tensor | None = None
    joints: list | None = None
    rest_reliable: bool = True
    align_fixed: tuple = ()
    joint_logits: list | None = None
    reposed: str = ""


@dataclass
class LevelOutput:
    """Prediction at one level k.

    vertices : (B, N_k, 3) predicted target pose.
    weights : (N_k, P) target skinning W_T^(k), or None (no layer at this level).
    source_weights : (N_k^S, P) source skinning W_S^(k), or None.
    rotations : (B, S, P, 3, 3), centroids : rest (S, P, 3), posed_centroids : (B, S, P, 3)
        the level's own part transforms J^(k) (None without a layer).
    transforms : (B, S, P, 4, 4) J^(k) as matrices, or None.
    handle_weights : (N_k, H_k), handle_transforms : (B, S, H_k, 4, 4)
        the handles whose LBS of the level's rest mesh gives ``vertices``
        (exactly for refine/K=0; an approximation for the hr=False / refine=False ablations).
    """

    vertices: torch.Tensor
    weights: torch.Tensor | None
    source_weights: torch.Tensor | None
    rotations: torch.Tensor | None
    centroids: torch.Tensor | None
    posed_centroids: torch.Tensor | None
    transforms: torch.Tensor | None
    handle_weights: torch.Tensor
    handle_transforms: torch.Tensor


@dataclass
class HMCOutput:
    levels: list = field(default_factory=list)  # LevelOutput per k, finest first

    def final_handles(self):
        """Level-0 rig: weights (N0, P(K+1)) and transforms (B, P(K+1), 4, 4) — (B, S, H, 4, 4) when packed."""
        out = self.levels[0]
        m = out.handle_transforms
        return out.handle_weights, (m[:, 0] if m.shape[1] == 1 else m)


class HMC(nn.Module):
    """Hierarchical mesh coarsening retargeter; see the module docstring."""

    def __init__(self, config: HMCConfig | None = None):
        super().__init__()
        self.config = config = config or HMCConfig()
        if config.levels < 0:
            raise ValueError(f"levels must be >= 0, got {config.levels}")
        if config.root_travel not in ("copy", "hip"):
            raise ValueError(f"root_travel must be 'copy' or 'hip', got {config.root_travel!r}")
        if config.translation not in ("decoder", "fk"):
            raise ValueError(f"translation must be 'decoder' or 'fk', got {config.translation!r}")
        if config.part_parents:
            config.part_parents = check_parents(config.part_parents, config.parts)
        elif config.translation == "fk":
            raise ValueError("translation='fk' needs part_parents (the part tree)")
        if config.joint_regressor and not config.part_parents:
            raise ValueError("joint_regressor needs part_parents (the part tree)")
        if config.joint_source not in ("own", "coarsest"):
            raise ValueError(f"joint_source must be 'own' or 'coarsest', got {config.joint_source!r}")
        if config.rest_align and config.translation != "fk":
            raise ValueError("rest_align needs translation='fk' (parts placed through the joint tree)")
        if len(config.rest_dead_zone) != 2 or not 0 <= config.rest_dead_zone[0] <= config.rest_dead_zone[1]:
            raise ValueError(f"rest_dead_zone must be (lo, hi) degrees with 0 <= lo <= hi, got {config.rest_dead_zone}")
        if not config.rotation_sharpness > 0:
            raise ValueError(f"rotation_sharpness must be > 0, got {config.rotation_sharpness}")
        n_layers = config.levels + 1 if config.hr else 1
        self.layers = nn.ModuleList(
            RetargetLayer(config.parts, config.code_dim, tuple(config.widths), config.hidden, config.decoder_hidden,
                          config.part_embed, config.source_residual,
                          config.source_fit, config.rotation_sharpness,
                          len(config.part_parents) if config.joint_regressor else 0, config.geodesic)
            for _ in range(n_layers)
        )

    @property
    def n_levels(self) -> int:
        return self.config.levels + 1

    def layer(self, k: int) -> RetargetLayer | None:
        """The layer of level k, or None (hr=False has a layer at the coarsest level only)."""
        if self.config.hr:
            return self.layers[k]
        return self.layers[0] if k == self.config.levels else None

    def _check_levels(self, levels: Sequence[GraphLevel]):
        if len(levels) != self.n_levels:
            raise ValueError(f"model has {self.n_levels} levels (K={self.config.levels}), hierarchy has {len(levels)}")

    def encode(self, levels: Sequence[GraphLevel], codes: bool = True) -> CharacterEncoding:
        """Rest-pose work for a character: skinning, rest codes, centroids and the per-level handle weights.

        ``codes=False`` leaves the rest codes out (``rest_codes`` all None; :meth:`with_codes` adds
        them): what re-posing a rest needs is the skinning and joint points only."""
        self._check_levels(levels)
        cfg = self.config
        K = cfg.levels
        weights, cents = [None] * (K + 1), [None] * (K + 1)
        for k in range(K, -1, -1):
            lay = self.layer(k)
            if lay is None:
                continue
            w = lay.skinning(levels[k])
            weights[k] = w
            cents[k] = lay.centroids(levels[k], w)
        hw = [None] * (K + 1)
        hw[K] = weights[K]
        for k in range(K - 1, -1, -1):
            lifted = levels[k].a_inv @ hw[k + 1]
            if not cfg.hr:
                hw[k] = lifted
            else:
                # w/o ref uses the same concatenation for its (approximate) rig.
                hw[k] = torch.cat([(1 - cfg.r) * weights[k], cfg.r * lifted], dim=1)
        joints = [None] * (K + 1)
        logits = [None] * (K + 1)
        if cfg.part_parents:
            for k in range(K + 1):
                if weights[k] is not None:
                    logits[k] = self.layer(k).joint_logits(levels[k])
                    joints[k] = joint_points(levels[k].rest, weights[k], levels[k], cfg.part_parents,
                                             logits=logits[k])
            if cfg.joint_source == "coarsest":
                # part j is rig joint j at every level, and all levels share coordinates
                joints = [joints[K] if j is not None else None for j in joints]
        lev = levels[K]
        floor = -lev.segment_max(-lev.rest[None, :, 1:2])[0, :, 0]  # (S,)
        root = self._root()
        top = joints[K][:, root] if joints[K] is not None else cents[K][:, root]
        root_height = (top[:, 1] - floor).detach().clamp_min(1e-3)
        enc = CharacterEncoding(list(levels), weights, [None] * (K + 1), cents, hw, root_height, joints,
                                joint_logits=logits)
        return self.with_codes(enc) if codes else enc

    def with_codes(self, enc: CharacterEncoding) -> CharacterEncoding:
        """``enc`` with its rest codes (in place; see :meth:`encode`): each level's pose code of its rest."""
        for k, w in enumerate(enc.weights):
            if w is not None and enc.rest_codes[k] is None:
                enc.rest_codes[k] = self.layer(k).encode(enc.levels[k], enc.levels[k].rest[None], w)
        return enc

    def _root(self) -> int:
        """The part whose motion is the root's: the first root of the part tree, else part 0."""
        parents = self.config.part_parents
        return next((j for j, p in enumerate(parents) if p < 0), 0)

    def pose_pyramid(self, levels: Sequence[GraphLevel], pose) -> list:
        """A pose at every level: pose (B, N0, 3) carried down with ``A`` (displacements), or a list as is."""
        if isinstance(pose, (list, tuple)):
            if len(pose) != len(levels):
                raise ValueError(f"need one pose per level ({len(levels)}), got {len(pose)}")
            return list(pose)
        if pose.dim() != 3 or pose.shape[1:] != levels[0].rest.shape:
            raise ValueError(f"pose must be (B, {levels[0].n_vertices}, 3), got {tuple(pose.shape)}")
        out = [pose]
        for k in range(len(levels) - 1):
            out.append(levels[k].restrict(out[-1], levels[k + 1].rest))
        return out

    def source_work(self, source: CharacterEncoding, pose) -> list:
        """The target-independent per-frame work: per level, the pose code and the measured
        source part motion ``(code, r_s, t_s, feat_s)`` (None for levels without a layer).
        Hand it to :meth:`retarget` (``work=``) to retarget the same poses onto several targets."""
        poses = self.pose_pyramid(source.levels, pose)
        work = [None] * (self.config.levels + 1)
        for k in range(self.config.levels, -1, -1):
            lay = self.layer(k)
            if lay is not None:
                ws = source.weights[k]
                work[k] = (lay.encode(source.levels[k], poses[k], ws),) + tuple(lay.source_motion(source.levels[k], poses[k], ws))
        return work

    def retarget(self, source: CharacterEncoding, pose, target: CharacterEncoding, work: list | None = None,
                 align="auto", vertices: bool = True) -> HMCOutput:
        """Retarget B source poses onto the target.

        source, target : from :meth:`encode` (same number of packed segments S).
        pose : (B, N0_src, 3) source poses at the finest level, or a list of (B, N_k_src, 3) per level.
        work : :meth:`source_work` of the same source and poses, if already computed.
        align : :meth:`pair_alignment` of the same pair, if already computed (it depends on
            the two rests only, so a caller retargeting chunks of frames computes it once).
        vertices : False skips each level's skinned vertices (``LevelOutput.vertices`` is None)
            where no other level needs them (``hr`` and ``refine``, the default): a caller that
            only wants the rig (:meth:`HMCOutput.final_handles`) saves an LBS per level.
        """
        cfg = self.config
        K = cfg.levels
        if source.levels[0].n_segments != target.levels[0].n_segments:
            raise ValueError(
                f"source has {source.levels[0].n_segments} packed characters, target {target.levels[0].n_segments}"
            )
        if work is None:
            work = self.source_work(source, pose)
        own = [None] * (K + 1)  # (R, t, M) of J^(k)
        rho = None  # (S,) root-travel scale
        if cfg.root_travel == "hip":
            rho = (target.root_height / source.root_height).clamp(0.5, 2.0)
        root, J = self._root(), len(cfg.part_parents)
        if isinstance(align, str):
            if align != "auto":
                raise ValueError(f"align must be a tensor, None or 'auto', got {align!r}")
            align = self.pair_alignment(source, target)
        skin = vertices or not (cfg.hr and cfg.refine)
        for k in range(K, -1, -1):
            lay = self.layer(k)
            if lay is None:
                continue
            code_pose, r_s, t_s, feat_s = work[k]
            r, t = lay.decode(code_pose - source.rest_codes[k], target.rest_codes[k], r_s, t_s, feat_s)
            r_src = r  # the rotations as the source's own rest sees them (its FK below)
            if align is not None:
                r = torch.cat([r[:, :, :J] @ align[None], r[:, :, J:]], dim=2)
            if cfg.translation == "fk":
                # a measurement of the source, like t_s: no gradient into the source skinning
                c_s, q_s = source.centroids[k].detach(), source.joints[k].detach()
                d = pivot_displacement(r_s, c_s, c_s + t_s, q_s, root)
                scaled = d if rho is None else d * rho[None, :, None]
                # Forward kinematics of the same rotations through each character's own joints; the
                # difference is what the proportions change (zero when S = T, so rec. stays exact).
                fk_t = forward_kinematics(r, target.centroids[k], target.joints[k], cfg.part_parents, scaled)
                fk_s = forward_kinematics(r_src, source.centroids[k], source.joints[k], cfg.part_parents, d)
                shift = (fk_t - target.centroids[k][:, :J]) - (fk_s - source.centroids[k][:, :J])
                # parts outside the tree get the root's travel correction only
                t = t + torch.cat([shift, (scaled - d)[:, :, None].expand(-1, -1, t.shape[2] - J, -1)], dim=2)
            elif rho is not None:
                t = t + ((rho - 1.0)[None, :, None] * t_s[:, :, root])[:, :, None]
            c = target.centroids[k]
            own[k] = (r, t, compose(r, c.expand_as(t), t))
        outs = [None] * (K + 1)
        for k in range(K, -1, -1):
            lev = target.levels[k]
            if own[k] is not None:
                r, t, m = own[k]
                cen, posed_c = target.centroids[k], target.centroids[k] + t
            else:
                r = t = m = cen = posed_c = None
            if k == K:
                handles = m
                verts = lbs(lev.rest, target.handle_weights[k], handles, lev) if skin else None
            elif not cfg.hr:
                handles = outs[k + 1].handle_transforms
                verts = lev.a_inv @ outs[k + 1].vertices
            else:
                handles = torch.cat([m, outs[k + 1].handle_transforms], dim=2)
                if cfg.refine:
                    verts = lbs(lev.rest, target.handle_weights[k], handles, lev) if skin else None
                else:
                    verts = (1 - cfg.r) * lbs(lev.rest, target.weights[k], m, lev) + cfg.r * (lev.a_inv @ outs[k + 1].vertices)
            outs[k] = LevelOutput(
                vertices=verts, weights=target.weights[k], source_weights=source.weights[k], rotations=r,
                centroids=cen, posed_centroids=posed_c, transforms=m,
                handle_weights=target.handle_weights[k], handle_transforms=handles,
            )
        return HMCOutput(outs)

    def pair_alignment(self, source: CharacterEncoding, target: CharacterEncoding) -> torch.Tensor | None:
        """What :meth:`retarget` composes on the decoded rotations for this pair: :meth:`rest_alignment`
        when ``rest_align`` is on and both rests are reliable, else None."""
        if self.config.rest_align and source.rest_reliable and target.rest_reliable:
            return self.rest_alignment(source, target)
        return None

    def rest_alignment(self, source: CharacterEncoding, target: CharacterEncoding) -> torch.Tensor:
        """``rest_align``: per tree part, the rotation (S, J, 3, 3) that turns the target's rest
        onto the source's (:func:`~hmc_usd.model.kinematics.rest_alignment`, through the joint
        points averaged over the levels), composed on the right of every level's decoded rotation.
        The target then takes the source's pose — where its bones point in the world — instead
        of the source's rotation relative to its own rest, so the two may be delivered in
        different rest poses (T, A, arms forward, legs apart).  With both in one rest it is the
        identity up to the dead zone."""
        cfg = self.config
        js = [j for j in source.joints if j is not None]
        jt = [j for j in target.joints if j is not None]
        lo, hi = (math.radians(float(x)) for x in cfg.rest_dead_zone)
        fixed = set(cfg.rest_fixed_parts) | set(source.align_fixed) | set(target.align_fixed)
        return rest_alignment(torch.stack(js).mean(0), torch.stack(jt).mean(0), cfg.part_parents, (lo, hi),
                              min_length=cfg.rest_min_bone, fixed=tuple(sorted(fixed)))

    def joints_on(self, levels: Sequence[GraphLevel], enc: CharacterEncoding) -> torch.Tensor:
        """Joint points (S, J, 3), averaged over the levels, of ``levels``' rest under ``enc``'s skinning
        and joint regressor (``enc`` may be the same character re-posed: same graphs, per-vertex values)."""
        cfg = self.config
        out = []
        for k, lev in enumerate(levels):
            if enc.weights[k] is None:
                continue
            if lev is enc.levels[k] and enc.joints and enc.joints[k] is not None:
                out.append(enc.joints[k])
                continue
            logits = enc.joint_logits[k] if enc.joint_logits else self.layer(k).joint_logits(enc.levels[k])
            out.append(joint_points(lev.rest, enc.weights[k], lev, cfg.part_parents, logits=logits))
        return torch.stack(out).mean(0)

    def repose_rest(self, levels: Sequence[GraphLevel], enc: CharacterEncoding, joints: torch.Tensor,
                    align: torch.Tensor, codes: bool = True):
        """A character re-posed into another rest, and encoded again there.

        ``levels``: the character as delivered; ``enc``: an encoding whose skinning to re-pose it
        with (of these levels, or of an earlier re-posing: same graphs); ``joints`` (S, J, 3) its
        joint points on ``levels`` (:meth:`joints_on`); ``align`` (S, J, 3, 3): a world rotation per
        tree part (:func:`~hmc_usd.model.kinematics.rest_alignment`); parts outside the tree stay.
        Each part's rigid motion ``G_j: x ↦ D_j (x − q_j) + q'_j`` turns it about its joint point,
        whose new place follows from its parent's (``q'_root = q_root``, ``q'_j = q'_p + D_p (q_j − q_p)``).
        Every level's rest is skinned with ``enc``'s handle weights and those motions, and
        :meth:`encode` runs on the re-posed levels (``codes`` passed on), so skinning, codes and
        joint points are predicted on a rest the network knows.  Returns ``(encoding, G)`` with G (S, P, 4, 4): a
        handle of part j of the new encoding maps the *delivered* rest through ``M_h G_j``.
        """
        import copy

        cfg = self.config
        P, J = cfg.parts, len(cfg.part_parents)
        q = joints
        S = q.shape[0]
        moved = [None] * J
        for j, p in enumerate(cfg.part_parents):
            moved[j] = q[:, j] if p < 0 else moved[p] + (align[:, p] @ (q[:, j] - q[:, p])[..., None])[..., 0]
        moved = torch.stack(moved, 1)
        g = torch.eye(4, dtype=q.dtype).repeat(S, P, 1, 1)
        g[:, :J, :3, :3] = align
        g[:, :J, :3, 3] = moved - (align @ q[..., None])[..., 0]
        new_levels = []
        for k, lev in enumerate(levels):
            hw = enc.handle_weights[k]
            reps = hw.shape[1] // P
            new = copy.copy(lev)
            new.rest = lbs(lev.rest, hw, g.repeat(1, reps, 1, 1)[None], lev)[0].to(lev.rest.dtype)
            new_levels.append(new)
        return self.encode(new_levels, codes=codes), g

    def forward(self, source_levels, pose, target_levels) -> HMCOutput:
        """Encode both characters and retarget (training path)."""
        return self.retarget(self.encode(source_levels), pose, self.encode(target_levels))

    def n_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
