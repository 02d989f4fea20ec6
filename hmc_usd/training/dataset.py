"""Training samples: paired (S → T with ground truth), self (S → S) and unpaired (S → T, no ground truth).

All characters share the ``cmu_mb`` rig, so one pose (:mod:`hmc_usd.data.poses`:
world-rotation changes + root displacement) drives any of them; posing is
LBS in torch (:func:`hmc_usd.model.lbs.lbs`) on the fly.  Everything a sample holds is in each character's
*normalised* space (:class:`hmc_usd.geometry.normalize.Normalization` fitted
to its rest vertices: bounding-box centre at 0, height 1): source frames in
the source's, target frames in the target's.

Usage::

    from hmc_usd.training.dataset import CharacterBank, RetargetSamples

    ds = RetargetSamples("train", seed=0)            # loads the cached characters + pose bank
    for batch in ds.batches(8):                        # list of 8 sample dicts, endless
        for s in batch:
            src = ds.bank.graph_levels(s["source"])    # list[GraphLevel] (k = 0, 1), cached
            tgt = ds.bank.graph_levels(s["target"])
            ...  s["source_posed"] (P, Vs, 3), s["target_posed"] (P, Vt, 3) ...

See hmc_usd/data/README.md for the sample dict.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..data import splits as _splits
from ..data.characters import DEFAULT_TARGET_VERTICES, Character, character_dir, load_character
from ..data.poses import (JointLimits, PoseBank, forward_world, hip_height, load_pose_bank, mirror_permutation,
                          mirror_poses, random_poses, root_index)
from ..geometry.normalize import Normalization
from ..model.lbs import lbs
from ..model.reduce import single_thread

KINDS = ("paired", "self", "unpaired", "rest")
#: Character variants RetargetSamples can draw (``variants=``): see :meth:`CharacterBank.variant`.
VARIANTS = ("rest_pose", "rigid", "remesh")
#: Re-tessellations used for training (dense ones are reduced to the working mesh anyway).
TRAIN_REMESH = ("lowpoly", "lowpoly_facets", "hard_edges", "slide")
#: What RetargetSamples draws unless told: "rest" (two characters, no poses) is for joint-head fits.
POSED_KINDS = KINDS[:3]


class CharacterBank:
    """Cached characters in memory, as torch tensors in normalised space.

    Parameters
    ----------
    names : list[str], character names (``human_0003``); all must be in the cache
        unless ``build`` (then missing ones are built, ~1.5 s each).
    cache_dir, target_vertices : where the npz live (see :mod:`hmc_usd.data.characters`).

    Per character ``name`` (all float32 unless said):
    ``rest[name]`` (V, 3) normalised rest vertices; ``weights[name]`` (V, J) skin
    weights; ``faces[name]`` (F, 3) int64; ``norm[name]`` Normalization;
    ``characters[name]`` the :class:`~hmc_usd.data.characters.Character` (world metres).
    """

    #: graph_levels(name, k_levels=K) rebuilds hierarchies deeper than the cached one (train._levels).
    deeper_levels = True

    def __init__(self, names, cache_dir=None, target_vertices: int = DEFAULT_TARGET_VERTICES, build: bool = False,
                 skip_missing: bool = False):
        self.names = list(names)
        self.dir = character_dir(cache_dir, target_vertices)
        missing = [n for n in self.names if not (self.dir / f"{n}.npz").is_file()]
        if missing and skip_missing and not build:
            self.names = [n for n in self.names if n not in set(missing)]
            missing = []
        if missing and build:
            from ..data.characters import build_cache

            build_cache(missing, cache_dir, target_vertices)
        elif missing:
            raise FileNotFoundError(
                f"{len(missing)} characters missing from {self.dir} (e.g. {missing[:3]}); run `hmc-usd data build`"
            )
        self.characters: dict = {}
        self.rest: dict = {}
        self.weights: dict = {}
        self.faces: dict = {}
        self.norm: dict = {}
        self._levels: dict = {}
        self._graph_levels: dict = {}
        for n in self.names:
            self.add(load_character(self.dir / f"{n}.npz"))

    def add(self, ch: Character, listed: bool = True) -> None:
        """Add (or replace) a character (``listed``: also in ``names``; variants are not)."""
        if listed and ch.name not in self.names:
            self.names.append(ch.name)
        norm = Normalization.fit(ch.vertices)
        self.characters[ch.name] = ch
        self.norm[ch.name] = norm
        self.rest[ch.name] = torch.from_numpy(norm.apply(ch.vertices).astype(np.float32))
        self.weights[ch.name] = torch.from_numpy(np.ascontiguousarray(ch.weights, np.float32))
        self.faces[ch.name] = torch.from_numpy(ch.faces.astype(np.int64))
        for cache in (self._levels, self._graph_levels):
            for key in [k for k in cache if k == ch.name or (isinstance(k, tuple) and k[0] == ch.name)]:
                del cache[key]

    def variant(self, name: str, variant: str, version: int, seed: int = 0) -> str:
        """Name of version ``version`` of ``variant`` of character ``name``, built (and added) on first use.

        variant : ``"rest_pose"`` (:func:`~hmc_usd.data.rest_poses.random_rest_pose`), ``"rigid"``
        (:func:`~hmc_usd.data.pieces.random_rigid`) or ``"remesh"`` (:func:`~hmc_usd.data.remesh.remesh`
        with a random recipe of :data:`TRAIN_REMESH`, then reduced to the working mesh the model sees
        at inference, ``working_mesh(densify=True)``, weights carried again).  Deterministic in
        (name, variant, version, seed); ~1 s to build, then cached in the bank.
        """
        key = f"{name}+{variant}{int(version)}"
        if key in self.characters:
            return key
        rng = np.random.default_rng([int(seed), VARIANTS.index(variant), int(version),
                                     *[ord(c) for c in name]])
        base = self.characters[name]
        if variant == "rest_pose":
            from ..data.rest_poses import random_rest_pose, with_rest_pose

            ch = with_rest_pose(base, random_rest_pose(rng), suffix=f"{variant}{version}")
        elif variant == "rigid":
            from ..data.pieces import random_rigid

            ch = random_rigid(base, rng, suffix=f"{variant}{version}")
        elif variant == "remesh":
            from hmc_usd.geometry.coarsen import working_mesh
            from hmc_usd.geometry.mesh import TriMesh

            from ..data.derive import carry_weights, derived
            from ..data.remesh import remesh

            recipe = TRAIN_REMESH[int(rng.integers(len(TRAIN_REMESH)))]
            r = remesh(base, recipe, rng, hierarchy=False)
            work = working_mesh(TriMesh(r.vertices.astype(np.float64), r.faces.astype(np.int64)),
                                len(self.characters[name].vertices), densify=True).mesh
            w, piece, _ = carry_weights(work.vertices, base)
            ch = derived(base, f"{variant}{version}", work.vertices, work.faces, w, piece, base.piece_names,
                         meta={"remesh": recipe, "working_mesh": True})
        else:
            raise ValueError(f"unknown variant {variant!r}; known: {', '.join(VARIANTS)}")
        self.add(ch, listed=False)
        return key

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, name: str) -> Character:
        return self.characters[name]

    def _level_key(self, name: str, k_levels: int | None):
        """Cache key of a hierarchy: ``name`` for the cached depth, ``(name, K)`` for a deeper one."""
        deeper = k_levels is not None and k_levels + 1 > len(self.characters[name].graphs)
        return (name, int(k_levels)) if deeper else name

    def level_data(self, name: str, k_levels: int | None = None) -> list:
        """``list[LevelData]`` (k = 0 working mesh, k = 1 coarse, ...), normalised vertices, for
        :func:`hmc_usd.model.graph_tensors.build_levels` (packing several characters).

        k_levels : K of a deeper hierarchy than the cached one (K = 1): the cached levels are kept and
            the coarsest is coarsened further with the cache's settings (ratio 0.6, ε = 0.01 of the
            working mesh's height).  ``build_hierarchy(levels=K)`` at inference does the same, except
            that it does not merge duplicate vertices of a coarse level before decimating it (QEM
            output has none on the training characters).  K at or below the cached depth returns
            the cached levels (``_levels`` in training cuts them to the model's).
        """
        key = self._level_key(name, k_levels)
        if key not in self._levels:
            from ..model.graph_tensors import LevelData

            ch, norm = self.characters[name], self.norm[name]
            verts = [ch.vertices, ch.coarse_vertices]
            faces = [ch.faces.astype(np.int64), ch.coarse_faces.astype(np.int64)]
            graphs, a_maps, a_inv = list(ch.graphs), list(ch.A), list(ch.A_inv)
            if key != name:
                from ..geometry.coarsen import build_hierarchy
                from ..geometry.mesh import TriMesh

                coarse = TriMesh(ch.coarse_vertices.astype(np.float64), faces[-1])
                # eps is a fraction of the mesh's height: rescale so it stays one of level 0's
                eps = 0.01 * TriMesh(ch.vertices.astype(np.float64), faces[0]).height / coarse.height
                hier = build_hierarchy(coarse, levels=int(k_levels) - len(ch.graphs) + 1, ratio=0.6, eps=eps)
                verts += [m.vertices for m in hier.meshes[1:]]
                faces += [m.faces.astype(np.int64) for m in hier.meshes[1:]]
                graphs += list(hier.graphs[1:])
                a_maps += list(hier.A)
                a_inv += list(hier.A_inv)
            verts = [norm.apply(v) for v in verts]
            k_count = len(graphs)
            self._levels[key] = [
                LevelData(verts[k], faces[k], graphs[k], a_inv[k] if k < k_count - 1 else None,
                          a_maps[k] if k < k_count - 1 else None)
                for k in range(k_count)
            ]
        return self._levels[key]

    def graph_levels(self, name: str, k_levels: int | None = None) -> list:
        """``list[GraphLevel]`` of one character (torch, built once and cached); k_levels as level_data."""
        key = self._level_key(name, k_levels)
        if key not in self._graph_levels:
            from ..model.graph_tensors import build_levels

            self._graph_levels[key] = build_levels([self.level_data(name, k_levels)])
        return self._graph_levels[key]

    def joint_transforms(self, name: str, delta, root) -> torch.Tensor:
        """(P, J, 4, 4) float32 rest → posed joint transforms in the character's normalised space.

        ``delta`` is a pose on the canonical rig; a character delivered in another rest pose
        (``rest_delta``) takes it relative to its own bind (:func:`hmc_usd.data.rest_poses.own_delta`).
        """
        ch = self.characters[name]
        hips = root_index(ch.joint_names)
        if ch.rest_delta is not None:  # delivered in another rest pose: the same joint rotations as the canonical
            from ..data.rest_poses import own_delta

            delta = own_delta(ch, delta)
        w = forward_world(delta, root, ch.bind_world, ch.parents, hips, hip_height(ch.bind_world, ch.joint_names))
        g = w @ np.linalg.inv(ch.bind_world)[None]
        return torch.from_numpy(self.norm[name].apply_transforms(g).astype(np.float32))

    def pose(self, name: str, delta, root) -> tuple[torch.Tensor, torch.Tensor]:
        """Pose character ``name``: returns posed normalised vertices (P, V, 3) and the
        joint transforms (P, J, 4, 4) (float32, torch LBS)."""
        g = self.joint_transforms(name, delta, root)
        with single_thread():
            return lbs(self.rest[name], self.weights[name], g), g


# One intra-op thread for tiny torch ops (model.reduce.single_thread): on a shared 2-core machine,
# 2 intra-op threads make each small LBS ~40x slower (0.25 -> 11 ms: the second thread waits for a
# busy core); measured in benchmarks/bench_loader.py.


class PoseSampler:
    """Draws poses: clip frames of a split (optionally mirrored) or random poses within joint limits.

    Parameters
    ----------
    bank : PoseBank restricted to the split's clips.
    limits : JointLimits (from the *train* clips) for random poses.
    bind_world, parents : the rig the limits are expressed on (any character of the shared rig).
    random_fraction : probability of a random pose; mirror_prob : probability of mirroring.
    root_motion : "full" (clip root path), "vertical" (drop x/z travel), "none" (root at bind).
    """

    def __init__(self, bank: PoseBank, limits: JointLimits | None, bind_world, parents, random_fraction=0.2,
                 mirror_prob=0.5, root_motion="full"):
        if len(bank) == 0:
            raise ValueError("the pose bank has no frames for this split")
        if root_motion not in ("full", "vertical", "none"):
            raise ValueError(f"root_motion must be full, vertical or none, got {root_motion!r}")
        self.bank, self.limits = bank, limits
        self.bind_world, self.parents = np.asarray(bind_world), np.asarray(parents)
        self.random_fraction = float(random_fraction) if limits is not None else 0.0
        self.mirror_prob, self.root_motion = float(mirror_prob), root_motion
        self.perm = mirror_permutation(bank.joint_names)

    def draw(self, rng: np.random.Generator, count: int = 1, contiguous: bool = False):
        """``count`` poses → (delta (P, J, 3, 3) float64, root (P, 3), info dict).

        ``contiguous``: consecutive frames of one clip (for temporal losses)."""
        if rng.random() < self.random_fraction:
            d, r = random_poses(rng, count, self.limits, self.bind_world, self.parents, self.bank.joint_names)
            info = {"clip": "random", "frames": [], "mirrored": False}
        else:
            if contiguous:
                i0 = int(rng.integers(len(self.bank)))
                rows = self.bank.clip_frames(self.bank.clips[self.bank.clip[i0]])
                start = int(rng.integers(max(1, len(rows) - count + 1)))
                idx = rows[np.minimum(np.arange(start, start + count), len(rows) - 1)]
            else:
                idx = rng.integers(len(self.bank), size=count)
            d = self.bank.delta[idx].astype(np.float64)
            r = self.bank.root[idx].astype(np.float64)
            mirrored = bool(rng.random() < self.mirror_prob)
            if mirrored:
                d, r = mirror_poses(d, r, self.perm)
            info = {"clip": [self.bank.clips[c] for c in self.bank.clip[idx]][0] if contiguous else
                    [self.bank.clips[c] for c in self.bank.clip[idx]],
                    "frames": self.bank.frame[idx].tolist(), "mirrored": mirrored}
        if self.root_motion == "vertical":
            r = r * np.array([0.0, 1.0, 0.0])
        elif self.root_motion == "none":
            r = np.zeros_like(r)
        return d, r, info


class SampleBatches:
    """``batches()`` for a sample stream with ``sample(rng)`` and a ``seed``."""

    def batches(self, batch_size: int, seed: int | None = None):
        """Endless iterator of ``list[dict]`` batches (samples have different vertex counts)."""
        rng = np.random.default_rng([self.seed if seed is None else int(seed), 0])
        while True:
            yield [self.sample(rng) for _ in range(batch_size)]


class RetargetSamples(SampleBatches, torch.utils.data.IterableDataset):
    """Endless stream of training samples (paired / self / unpaired, or rest) for one split.

    Parameters
    ----------
    split : "train", "val" or "test" (characters and clips from :mod:`hmc_usd.data.splits`).
    kinds, kind_weights : which sample kinds, with what probability ("rest": two characters'
        rest meshes and rigs, no poses; never drawn unless named).
    character_kinds : ("human", "stylized") or a subset.
    poses_per_sample : P, poses per sample (sharing the pair).
    contiguous : those P poses are consecutive clip frames.
    random_fraction, mirror_prob, root_motion : see :class:`PoseSampler`.
    seed : the stream is a deterministic function of (seed, worker id).
    bank, pose_bank : reuse already loaded ones (e.g. train and val sharing a bank).
    build : build missing characters / the pose bank; skip_missing : use only the cached
        characters of the split (e.g. while the cache is still being built).
    variants : character variants to draw sources and targets from (:data:`VARIANTS`:
        ``"rest_pose"``, ``"rigid"``, ``"remesh"``); empty (default) leaves every sample unchanged.
    variant_weights : probability of each variant for each side of a sample, independently (the
        rest of the probability keeps the cached character); default 0.2 each.
    variant_versions : distinct versions per (character, variant), built on first use and kept
        in the bank (memory: ~0.5 MB each).
    variant_kinds : ``{variant: sample kinds}`` limiting where a variant is drawn (default: every
        kind); e.g. ``{"rest_pose": ("rest",)}`` trains skinning and joint points on other rests
        without asking the pose decoders for a rest offset they cannot see (they transfer
        rotations relative to each character's rest; inference re-poses the rests instead).
    """

    def __init__(self, split: str = "train", kinds=POSED_KINDS, kind_weights=(0.7, 0.15, 0.15),
                 character_kinds=("human", "stylized"), poses_per_sample: int = 1, contiguous: bool = False,
                 random_fraction: float = 0.2, mirror_prob: float = 0.5, root_motion: str = "full", seed: int = 0,
                 cache_dir=None, target_vertices: int = DEFAULT_TARGET_VERTICES, bank: CharacterBank | None = None,
                 pose_bank: PoseBank | None = None, build: bool = False, skip_missing: bool = False,
                 variants=(), variant_weights=None, variant_versions: int = 8, variant_kinds=None):
        super().__init__()
        self.variants = tuple(variants)
        bad = set(self.variants) - set(VARIANTS)
        if bad:
            raise ValueError(f"unknown variants {sorted(bad)}; known: {VARIANTS}")
        vw = np.full(len(self.variants), 0.2) if variant_weights is None else np.asarray(variant_weights, np.float64)
        if len(vw) != len(self.variants) or np.any(vw < 0) or vw.sum() > 1 + 1e-9:
            raise ValueError("variant_weights: one non-negative probability per variant, summing to at most 1")
        self.variant_p = vw
        self.variant_versions = int(variant_versions)
        self.variant_kinds = {str(k): tuple(v) for k, v in (variant_kinds or {}).items()}
        if set(self.variant_kinds) - set(self.variants):
            raise ValueError(f"variant_kinds names variants not drawn: {sorted(set(self.variant_kinds) - set(self.variants))}")
        if any(set(v) - set(KINDS) for v in self.variant_kinds.values()):
            raise ValueError(f"variant_kinds: unknown sample kinds; known: {KINDS}")
        if self.variant_versions < 1:
            raise ValueError("variant_versions must be ≥ 1")
        self.split = split
        self.kinds = tuple(kinds)
        unknown = set(self.kinds) - set(KINDS)
        if unknown:
            raise ValueError(f"unknown sample kinds {sorted(unknown)}; known: {KINDS}")
        p = np.asarray(kind_weights[: len(self.kinds)], np.float64)
        self.kind_p = p / p.sum()
        names = _splits.characters(split, character_kinds)
        self.bank = bank if bank is not None else CharacterBank(names, cache_dir, target_vertices, build=build,
                                                                skip_missing=skip_missing)
        self.names = [n for n in names if n in self.bank.characters]
        if len(self.names) < 2:
            raise ValueError(f"split {split!r} has {len(self.names)} characters; need at least 2")
        full_bank = pose_bank if pose_bank is not None else load_pose_bank(
            Path(cache_dir) / "poses" / "v1_30fps.npz" if cache_dir else None, build=build)
        ref = self.bank[self.names[0]]
        train_bank = full_bank.select(_splits.clips("train", full_bank.clips))
        limits = JointLimits.from_bank(train_bank, ref.bind_world, ref.parents) if random_fraction > 0 else None
        self.poses = PoseSampler(full_bank.select(_splits.clips(split, full_bank.clips)), limits, ref.bind_world,
                                 ref.parents, random_fraction, mirror_prob, root_motion)
        self.poses_per_sample = int(poses_per_sample)
        self.contiguous = bool(contiguous)
        self.seed = int(seed)

    def sample(self, rng: np.random.Generator) -> dict:
        """One sample dict (see hmc_usd/data/README.md)."""
        kind = self.kinds[int(rng.choice(len(self.kinds), p=self.kind_p))]
        i = int(rng.integers(len(self.names)))
        src = self.names[i]
        if kind == "self":
            tgt = src
        else:
            j = int(rng.integers(len(self.names) - 1))
            tgt = self.names[j + (j >= i)]
        if self.variants:  # drawn only when asked, so samples without variants are unchanged
            src = self._maybe_variant(src, rng, kind)
            tgt = src if kind == "self" else self._maybe_variant(tgt, rng, kind)
        b = self.bank
        out = {
            "kind": kind,
            "source": src,
            "target": tgt,
            "source_rest": b.rest[src],
            "source_posed": None,
            "source_faces": b.faces[src],
            "source_weights": b.weights[src],
            "source_transforms": None,
            "target_rest": b.rest[tgt],
            "target_faces": b.faces[tgt],
            "target_weights": b.weights[tgt],
            "target_posed": None,
            "target_transforms": None,
            "pose": None,
        }
        if kind == "rest":  # the two rest meshes and rigs only (joint-head fits): no pose is drawn
            return out
        delta, root, out["pose"] = self.poses.draw(rng, self.poses_per_sample, self.contiguous)
        s_posed, s_g = b.pose(src, delta, root)
        out["source_posed"], out["source_transforms"] = s_posed, s_g
        if kind == "self":
            out["target_posed"], out["target_transforms"] = s_posed, s_g
        elif kind == "paired":
            out["target_posed"], out["target_transforms"] = b.pose(tgt, delta, root)
        return out

    def _maybe_variant(self, name: str, rng: np.random.Generator, kind: str) -> str:
        u = rng.random()
        edges = np.cumsum(self.variant_p)
        k = int(np.searchsorted(edges, u, side="right"))
        if k >= len(self.variants):
            return name
        version = int(rng.integers(self.variant_versions))  # drawn either way: the stream does not depend on kinds
        if kind not in self.variant_kinds.get(self.variants[k], KINDS):
            return name
        return self.bank.variant(name, self.variants[k], version, self.seed)

    def __iter__(self):
        info = torch.utils.data.get_worker_info()
        worker = info.id if info is not None else 0
        rng = np.random.default_rng([self.seed, worker])
        while True:
            yield self.sample(rng)

    def fixed(self, count: int, seed: int = 1234) -> list:
        """A fixed list of ``count`` samples (for validation): same samples every call."""
        rng = np.random.default_rng([int(seed), 99])
        return [self.sample(rng) for _ in range(count)]
