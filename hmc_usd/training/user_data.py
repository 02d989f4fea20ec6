"""A studio's own library for fine-tuning: UsdSkel characters with animations, paired by joint names.

:func:`load_user_characters` reads every animated SkelRoot in a directory of
USD files (``*.usd``, ``*.usda``, ``*.usdc``; ``*_target.*`` files are
skipped) through :func:`hmc_usd.usd.read_skel.read_skinned` (UsdSkel's own
weights, bind and animated joints, canonical frame), reduces each to working
resolution (weights carried by the barycentric map, hierarchy and graphs
built once) and turns its animation into poses (world-rotation changes
relative to the bind, root displacement in units of the root's bind height:
:mod:`hmc_usd.data.poses`).  Each piece is reduced (or, when low-poly,
subdivided) the way ``--method hmc`` prepares a mesh at inference, so the
model trains on the working mesh it will later see.

:class:`UserSamples` pairs characters whose joint *leaf names* are the same
set (order may differ): a sample poses the source with one of its own frames
and the target with the same per-joint world-rotation changes — the
world-rotation transfer the evaluation uses for UsdSkel ground truth.
Sample dicts have the same keys as :class:`hmc_usd.training.dataset.RetargetSamples`.

Validation must not see the training poses: the last ``holdout`` fraction of
every character's animation (contiguous, since neighbouring frames are nearly
the same pose) is kept out of :meth:`UserSamples.sample` and is all that
:meth:`UserSamples.fixed` draws from; :meth:`UserSamples.holdout_times` gives
those frames' time codes, to evaluate on them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..data.characters import DEFAULT_TARGET_VERTICES, reduce_rig
from ..data.poses import motion_to_pose
from .dataset import CharacterBank, SampleBatches

USD_SUFFIXES = (".usd", ".usda", ".usdc")


def _leaf(name: str) -> str:
    return str(name).rsplit("/", 1)[-1]


def load_user_characters(directory, target_vertices: int = DEFAULT_TARGET_VERTICES, densify: bool = True,
                         joint_map: dict | None = None) -> list:
    """Read a directory of UsdSkel characters.

    ``densify`` subdivides low-poly meshes as ``--method hmc`` does by default (its ``densify``).
    ``joint_map`` renames joints (leaf name → shared name) before characters are paired, for
    rigs that share a skeleton under other names (``"mixamorig:Hips"`` → ``"Hips"``).

    Returns
    -------
    list of (Character, delta (T, J, 3, 3) float64, root (T, 3) float64), one per animated SkelRoot;
    Character names are ``"<file stem>:<SkelRoot path>"`` and joint names are leaf names.
    """
    from pxr import UsdSkel

    from ..structures import SkinnedCharacter
    from ..usd.read_skel import read_skinned
    from ..usd.read_source import find_sources, read_source
    from ..usd.stage import open_stage

    out = []
    files = library_files(directory)
    for path in files:
        _check_composed_files(path)
        stage = open_stage(str(path))
        for prim_path in find_sources(stage):
            if not stage.GetPrimAtPath(prim_path).IsA(UsdSkel.Root):
                continue
            sk = read_skinned(stage, prim_path)
            src = read_source(stage, source=prim_path, frames=None)
            # read_source's merged mesh order may differ from read_skinned's: match rest vertices.
            from scipy.spatial import cKDTree

            d, idx = cKDTree(sk.rest_vertices).query(src.rest_vertices)
            if d.max() > 1e-4 * max(1.0, sk.height()):
                raise ValueError(f"{path}:{prim_path}: rest meshes of the two readers do not match ({d.max():.3g})")
            _check_weights(sk, path)
            weights = np.asarray(sk.weights[idx].todense())
            weights /= weights.sum(1, keepdims=True)
            names = [_leaf(n) for n in sk.joint_names]
            if joint_map:
                names = [joint_map.get(n, n) for n in names]
                dup = sorted({n for n in names if names.count(n) > 1})
                if dup:
                    raise ValueError(f"{path}:{prim_path}: the joint map gives two joints the name {dup[0]!r}")
            rig = SkinnedCharacter(src.rest_vertices.copy(), src.faces.copy(), weights, names,
                                   np.asarray(sk.parents, np.int64), sk.bind_world.copy(),
                                   bone_tails=sk.bind_world[:, :3, 3].copy())
            ch = reduce_rig(rig, f"{path.stem}:{prim_path}", target_vertices, densify=densify,
                            meta={"file": str(path), "prim": prim_path,
                                  "times": [float(t) for t in sk.times]})
            # Rotation changes must be rotations (UsdSkel allows scale): polar factor.
            u, _, vt = np.linalg.svd(sk.world[..., :3, :3])
            world = sk.world.copy()
            world[..., :3, :3] = u @ vt
            delta, root = motion_to_pose(world, sk.bind_world, names)
            out.append((ch, delta, root))
    return out


def library_files(directory) -> list:
    """The USD files of a library folder, sorted (``*_target.*`` left out).

    Only regular files are ever opened (a symbolic link counts as its target): a FIFO, socket
    or device named ``a.usda`` would block the reader or feed it endless bytes, so any entry
    with a USD suffix that is not a regular file is refused (BadInputError naming it) before
    anything is read.
    """
    import os
    import stat

    from ..errors import bad_input

    out = []
    for path in sorted(Path(directory).iterdir()):
        if path.suffix not in USD_SUFFIXES or path.stem.endswith("_target"):
            continue
        try:
            mode = os.stat(path).st_mode  # never opens it (a FIFO's open would block)
        except OSError as exc:
            raise bad_input(f"cannot read this library file ({exc.strerror})", str(path)) from None
        if not stat.S_ISREG(mode):
            kind = ("a directory" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode)
                    else "a socket" if stat.S_ISSOCK(mode) else "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode)
                    else "not a regular file")
            raise bad_input(f"{kind}, not a USD file; a --data library holds regular USD files only "
                            "(move it out of the folder)", str(path))
        out.append(path)
    return out


def _check_composed_files(path) -> None:
    """:func:`hmc_usd.usd.stage.check_composed_files`, its message saying what a --data library needs."""
    from ..errors import BadInputError
    from ..usd.stage import check_composed_files

    try:
        check_composed_files(path)
    except BadInputError as exc:
        raise BadInputError(f"{exc}; a --data library's layers must be regular USD files") from None


def _check_weights(sk, path) -> None:
    """Refuse a character with vertices that no joint weighs (all weights zero, or not finite): UsdSkel
    leaves them unskinned, and training normalises weights per vertex (0 / 0)."""
    from ..errors import bad_input

    w = sk.weights
    sums = np.asarray(w.sum(1)).ravel()
    bad = ~(np.isfinite(sums) & (sums > 0))  # a NaN weight makes its row's sum NaN
    if not bad.any():
        return
    first = int(np.flatnonzero(bad)[0])
    mesh = next((m for m in sk.meshes if m.start <= first < m.start + m.count), None)
    where = f" (the first: vertex {first - mesh.start} of {mesh.prim_path})" if mesh else f" (the first: vertex {first})"
    raise bad_input(f"{int(bad.sum())} of {len(bad)} vertices have no joint weights (all zero or not finite)"
                    f"{where}; fine-tuning needs every vertex weighted to a joint", str(path), sk.prim_path or None)


def group_by_joints(characters) -> dict:
    """``{frozenset(leaf joint names): [Character name, ...]}``."""
    groups: dict = {}
    for ch in characters:
        groups.setdefault(frozenset(ch.joint_names), []).append(ch.name)
    return groups


class UserSamples(SampleBatches):
    """Paired / self samples from a user library (see module docstring).

    ``shared_rig = False``: the characters bring their own rigs, so the joint
    losses of the training rig (``joint_ce``, ``joint_l2``) do not apply.

    Parameters
    ----------
    directory : folder of USD files; target_vertices : working resolution.
    kinds, kind_weights : as RetargetSamples ("unpaired" pairs characters of *different* rigs too).
    holdout : fraction of each animation (its last frames) kept for validation only (0: none;
        then :meth:`fixed` validates on training frames).
    densify, joint_map : see :func:`load_user_characters`.
    """

    shared_rig = False

    def __init__(self, directory, target_vertices: int = DEFAULT_TARGET_VERTICES, kinds=("paired", "self"),
                 kind_weights=(0.8, 0.2), seed: int = 0, poses_per_sample: int = 1, holdout: float = 0.0,
                 densify: bool = True, joint_map: dict | None = None):
        holdout = float(holdout)
        if not 0.0 <= holdout < 1.0:
            raise ValueError(f"holdout must be in [0, 1), got {holdout:g}")
        loaded = load_user_characters(directory, target_vertices, densify, joint_map)
        if not loaded:
            raise ValueError(f"no animated UsdSkel characters in {directory}")
        self.bank = CharacterBank([])
        self.motions = {}
        self.rows = {}  # name -> (training frame rows, held-out frame rows)
        for ch, delta, root in loaded:
            self.bank.add(ch)
            self.motions[ch.name] = (delta, root)
            n = len(delta)
            # at least one held-out frame when holdout > 0 (a short clip too), at least one training frame
            cut = n - min(int(np.ceil(holdout * n - 1e-9)), n - 1)
            self.rows[ch.name] = (np.arange(cut), np.arange(cut, n))
        self.holdout = holdout
        self.names = list(self.bank.names)  # its own characters (the bank may be shared: MixedSamples)
        # validation draws from these (all of them when no clip is long enough to hold a frame out)
        self.held_names = [n for n in self.names if len(self.rows[n][1])] or self.names
        self.groups = group_by_joints([self.bank[n] for n in self.bank.names])
        self.pairable = [g for g in self.groups.values() if len(g) >= 2]
        kinds = tuple(kinds)
        if "paired" in kinds and not self.pairable:
            keep = [i for i, k in enumerate(kinds) if k != "paired"]
            kinds, kind_weights = tuple(kinds[i] for i in keep), tuple(kind_weights[i] for i in keep)
        if not kinds:
            raise ValueError("no two characters share joint names; nothing to pair")
        p = np.asarray(kind_weights, np.float64)
        self.kinds, self.kind_p = kinds, p / p.sum()
        self.seed, self.poses_per_sample = int(seed), int(poses_per_sample)

    def _reorder(self, delta, src: str, tgt: str):
        """Source joint order → target joint order (by leaf name)."""
        s_names = self.bank[src].joint_names
        idx = [s_names.index(n) for n in self.bank[tgt].joint_names]
        return delta[:, idx]

    def split_times(self, name: str) -> tuple:
        """USD time codes of character ``name``'s (training, held-out) frames."""
        times = self.bank[name].meta["times"]
        return tuple([times[i] for i in rows] for rows in self.rows[name])

    def holdout_times(self, name: str) -> list:
        """USD time codes of character ``name``'s held-out frames (empty without a holdout)."""
        return self.split_times(name)[1]

    def sample(self, rng: np.random.Generator, held_out: bool = False) -> dict:
        """One training sample (``held_out``: posed with held-out frames only, for validation)."""
        kind = self.kinds[int(rng.choice(len(self.kinds), p=self.kind_p))]
        names = self.held_names if held_out else self.names
        if kind == "paired":
            groups = [g for g in self.pairable if set(g) & set(names)]
            group = groups[int(rng.integers(len(groups)))] if groups else self.pairable[0]
            src = str(rng.choice([n for n in group if n in names] or group))
            tgt = str(rng.choice([n for n in group if n != src]))
        elif kind == "self":
            src = tgt = names[int(rng.integers(len(names)))]
        else:  # unpaired: never a validation sample (it has no target pose)
            src, tgt = (str(x) for x in rng.choice(self.names, 2, replace=False))
        delta, root = self.motions[src]
        rows = self.draw_rows(rng, src, held_out)
        b = self.bank
        out = self.sample_dict(kind, src, tgt, rows)
        s_posed, s_g = out["source_posed"], out["source_transforms"]
        if kind == "self":
            out["target_posed"], out["target_transforms"] = s_posed, s_g
        elif kind == "paired":
            out["target_posed"], out["target_transforms"] = b.pose(tgt, self._reorder(delta[rows], src, tgt), root[rows])
        return out

    def draw_rows(self, rng: np.random.Generator, src: str, held_out: bool = False) -> np.ndarray:
        """``poses_per_sample`` frame rows of ``src``'s motion (held-out rows when asked and there are some)."""
        train_rows, val_rows = self.rows[src]
        pool = val_rows if held_out and len(val_rows) else train_rows
        return pool[rng.integers(len(pool), size=self.poses_per_sample)]

    def sample_dict(self, kind: str, src: str, tgt: str, rows, source_weights=None, target_weights=None) -> dict:
        """A sample with ``src`` posed by its own ``rows``; the target's pose left to the caller (``None``)."""
        b = self.bank
        delta, root = self.motions[src]
        s_posed, s_g = b.pose(src, delta[rows], root[rows])
        return {
            "kind": kind, "source": src, "target": tgt,
            "source_rest": b.rest[src], "source_posed": s_posed, "source_faces": b.faces[src],
            "source_weights": b.weights[src] if source_weights is None else source_weights,
            "source_transforms": s_g,
            "target_rest": b.rest[tgt], "target_faces": b.faces[tgt],
            "target_weights": b.weights[tgt] if target_weights is None else target_weights,
            "target_posed": None, "target_transforms": None,
            "pose": {"clip": [src] * len(rows), "frames": np.asarray(rows).tolist(), "mirrored": False},
        }  # fmt: skip

    def fixed(self, count: int, seed: int = 1234) -> list:
        """A fixed list of ``count`` paired (or, without pairs, self) samples, for validation:
        posed with held-out frames only (training frames when ``holdout`` is 0)."""
        rng = np.random.default_rng([int(seed), 99])
        out = []
        while len(out) < count:
            s = self.sample(rng, held_out=True)
            if s["target_posed"] is not None:
                out.append(s)
        return out


class MixedSamples(SampleBatches):
    """A user library mixed with the base training data, against forgetting.

    Fine-tuning on a few characters alone makes the model worse on every other
    character (BENCHMARKS.md, "Fine-tuning on your own characters"); replaying
    base samples (:class:`~hmc_usd.training.dataset.RetargetSamples`) with
    probability ``base_fraction`` keeps it near the base model elsewhere.
    Both streams share one :class:`~hmc_usd.training.dataset.CharacterBank` (the
    base bank, with the user's characters added), which the losses look names
    up in.  ``shared_rig = False``: the joint losses stay off, as for a user
    library alone.  :meth:`fixed` is the user library's held-out validation.
    """

    shared_rig = False

    def __init__(self, user: UserSamples, base, base_fraction: float = 0.5, seed: int = 0):
        base_fraction = float(base_fraction)
        if not 0.0 < base_fraction < 1.0:
            raise ValueError(f"base_fraction must be in (0, 1), got {base_fraction:g}")
        clash = set(user.names) & set(base.bank.names)
        if clash:
            raise ValueError(f"user characters named like base characters: {sorted(clash)[:3]}")
        for name in user.names:
            base.bank.add(user.bank[name])
        user.bank = base.bank
        self.user, self.base, self.bank = user, base, base.bank
        self.base_fraction, self.seed = base_fraction, int(seed)

    def sample(self, rng: np.random.Generator) -> dict:
        return (self.base if rng.random() < self.base_fraction else self.user).sample(rng)

    def fixed(self, count: int, seed: int = 1234) -> list:
        return self.user.fixed(count, seed)
