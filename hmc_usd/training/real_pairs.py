"""Training pairs between real characters of different rigs, with the pose taken *absolutely*.

:class:`~hmc_usd.training.user_data.UserSamples` pairs characters of one rig by the world-rotation
change of each joint from its own bind, so a T-posed target driven by an A-posed source keeps its
arms out: right for one rig in one rest, wrong across rests.  Here any two humanoids pair
(``"cross"`` samples): each limb bone of the target (upper arm, forearm, thigh, shin; found by
:func:`hmc_usd.eval.limbs.limb_joints`) takes the source's rotation change expressed in the target's
body frame, then the swing that makes it point where the source's bone points; torso joints follow
the source's root, hands and feet their forearm and shin.  ``"self"`` samples (a character onto
itself) are kept for the copy case.

:func:`prepare_library` imports the training split's animated humanoids (a few clips each) as the
folder these samples read.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..eval.limbs import BONES, body_frame, limb_joints
from .user_data import UserSamples

#: Clips preferred for training, in this order (matched in the clip name, case-insensitive).
PREFERRED_CLIPS = ("walk", "run", "idle", "jump", "punch", "dance", "wave")


def _min_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(P, 3, 3)``: the smallest rotations taking unit vectors ``a`` ``(P, 3)`` to unit vectors ``b``."""
    v = np.cross(a, b)
    c = np.sum(a * b, axis=1)
    s = np.linalg.norm(v, axis=1)
    k = np.zeros((len(a), 3, 3))
    axis = np.where(s[:, None] > 1e-9, v / np.maximum(s, 1e-12)[:, None], 0.0)
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    k[:, 1, 0], k[:, 2, 0], k[:, 2, 1] = axis[:, 2], -axis[:, 1], axis[:, 0]
    ang = np.arctan2(s, c)
    r = np.eye(3)[None] + np.sin(ang)[:, None, None] * k + (1 - np.cos(ang))[:, None, None] * (k @ k)
    opposite = (s <= 1e-9) & (c < 0)  # half a turn about any axis normal to a
    if np.any(opposite):
        for i in np.flatnonzero(opposite):
            n = np.cross(a[i], [1.0, 0, 0] if abs(a[i, 0]) < 0.9 else [0, 1.0, 0])
            n /= np.linalg.norm(n)
            r[i] = 2 * np.outer(n, n) - np.eye(3)
    return r


def parents_first(parents) -> list:
    """The joints of a tree (``parents``: -1 for a root) ordered so that each comes after its parent,
    whatever the file's order."""
    order, seen = [], set()

    def visit(j):
        if j in seen:
            return
        if parents[j] >= 0:
            visit(int(parents[j]))
        seen.add(j)
        order.append(j)

    for j in range(len(parents)):
        visit(j)
    return order


class RigMap:
    """A humanoid rig's limb bones, body frame and, per joint, which bone drives it (``-1``: the root)."""

    def __init__(self, joint_names, parents, bind_world, drive_parents=None):
        """``drive_parents``: the tree that decides which bone drives a joint (default ``parents``;
        :func:`hmc_usd.training.real_parts.attached_parents` re-attaches IK feet to their shins)."""
        pos = np.asarray(bind_world)[:, :3, 3]
        self.bones = limb_joints(joint_names, parents, pos)
        self.frame = body_frame(pos, self.bones)
        self.dirs = {}
        for b in BONES:
            j0, j1 = self.bones[b]
            d = pos[j1] - pos[j0]
            self.dirs[b] = d / np.linalg.norm(d)
        heads = {self.bones[b][0]: k for k, b in enumerate(BONES)}
        tails = {self.bones[b][1]: k for k, b in enumerate(BONES) if b.startswith(("forearm", "shin"))}
        parents = np.asarray(parents if drive_parents is None else drive_parents)
        self.driver = np.full(len(parents), -1, dtype=int)
        for j in parents_first(parents):
            if j in heads:
                self.driver[j] = heads[j]
            elif j in tails or (parents[j] >= 0 and self.driver[parents[j]] >= 0
                                and BONES[self.driver[parents[j]]].startswith(("forearm", "shin"))):
                # the hand / foot and below follow the forearm / shin (a tail joint's own delta is its bone's)
                self.driver[j] = tails.get(j, self.driver[parents[j]])
        self.root = 0
        # joint → role one-hot (J, 9): the eight bones, then the torso (every joint no bone drives)
        self.roles = np.zeros((len(parents), len(BONES) + 1), dtype=np.float32)
        self.roles[np.arange(len(parents)), np.where(self.driver >= 0, self.driver, len(BONES))] = 1.0


def absolute_transfer(delta_s: np.ndarray, src: RigMap, tgt: RigMap, tgt_joints: int) -> np.ndarray:
    """``(P, J_T, 3, 3)`` world-rotation changes posing the target as the source's ``delta_s`` ``(P, J_S, 3, 3)``.

    Each limb bone of the target turns by the source bone's change (in the target's body frame), then
    by the swing that points it where the source bone points; torso joints take the source root's
    change; hands and feet their forearm's and shin's.
    """
    a = tgt.frame @ src.frame.T  # source body frame → target body frame
    conj = lambda r: a[None] @ r @ a.T[None]  # noqa: E731 - a change expressed in the target's frame
    p = delta_s.shape[0]
    bone_delta = []
    for b in BONES:
        j0s = src.bones[b][0]
        r = conj(delta_s[:, j0s])
        u = (a @ (delta_s[:, j0s] @ src.dirs[b]).T).T  # where the source bone points, target frame
        w = r @ tgt.dirs[b]
        bone_delta.append(_min_rotation(w, u) @ r)
    out = np.repeat(conj(delta_s[:, src.root])[:, None], tgt_joints, axis=1)
    for j in range(tgt_joints):
        if tgt.driver[j] >= 0:
            out[:, j] = bone_delta[tgt.driver[j]]
    assert out.shape == (p, tgt_joints, 3, 3)
    return out


class CrossRigSamples(UserSamples):
    """:class:`UserSamples` plus ``"cross"`` samples between any two humanoids of the library (see module docstring).

    ``kinds`` / ``kind_weights``: of ``"cross"``, ``"self"``, ``"paired"`` (same rig, relative transfer).
    Characters whose rig has no recognisable limbs take part in ``"self"`` samples only.
    """

    def __init__(self, directory, kinds=("cross", "self"), kind_weights=(0.8, 0.2), **kw):
        super().__init__(directory, kinds=("self",), kind_weights=(1.0,), **kw)
        self.maps = {}
        for n in self.names:
            ch = self.bank[n]
            try:
                self.maps[n] = RigMap(ch.joint_names, ch.parents, ch.bind_world)
            except ValueError:
                continue
        keep = [i for i, k in enumerate(kinds) if k != "cross" or len(self.maps) >= 2]
        if not keep:
            raise ValueError("fewer than two humanoids with recognisable limbs; nothing to pair")
        p = np.asarray([kind_weights[i] for i in keep], np.float64)
        self.cross_kinds, self.cross_p = tuple(kinds[i] for i in keep), p / p.sum()

    def sample(self, rng: np.random.Generator, held_out: bool = False) -> dict:
        kind = self.cross_kinds[int(rng.choice(len(self.cross_kinds), p=self.cross_p))]
        if kind != "cross":
            self.kinds, self.kind_p = (kind,), np.ones(1)
            return super().sample(rng, held_out)
        names = [n for n in (self.held_names if held_out else self.names) if n in self.maps]
        src = str(rng.choice(names or list(self.maps)))
        tgt = str(rng.choice([n for n in self.maps if n != src]))
        delta, root = self.motions[src]
        rows = self.draw_rows(rng, src, held_out)
        # the skinning terms compare the two characters' skins joint by joint: here role by role
        # (bone or torso), the one joint order both rigs share
        out = self.sample_dict("paired", src, tgt, rows, *(self._role_weights(n) for n in (src, tgt)))
        t_delta = absolute_transfer(delta[rows], self.maps[src], self.maps[tgt], len(self.bank[tgt].joint_names))
        out["target_posed"], out["target_transforms"] = self.bank.pose(tgt, t_delta, root[rows])
        return out

    def _role_weights(self, name: str):
        """``(V, 9)`` the character's skinning pooled by :attr:`RigMap.roles` (same type as the bank's weights)."""
        import torch

        w = self.bank.weights[name]
        roles = self.maps[name].roles
        if isinstance(w, torch.Tensor):
            return w @ torch.from_numpy(roles).to(w.dtype)
        return np.asarray(w) @ roles


def prepare_library(data_root, folder, clips_per_character: int = 2, split: str = "train") -> list:
    """Import the ``split``'s animated humanoids into ``folder``, one file per (character, clip).

    Up to ``clips_per_character`` clips each, preferring :data:`PREFERRED_CLIPS`.  Returns the files.
    """
    from ..eval.real_lib import split as lib_split
    from ..gltf import read_gltf
    from ..usd.from_gltf import write_import

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for c in lib_split(data_root, split, humanoid=True):
        char = read_gltf(c.file)
        if not char.clips:
            continue
        names = [cl.name for cl in char.clips]

        def rank(n):
            hits = [i for i, p in enumerate(PREFERRED_CLIPS) if re.search(p, n, re.I)]
            return (hits[0] if hits else len(PREFERRED_CLIPS), names.index(n))

        for clip in sorted(names, key=rank)[:clips_per_character]:
            tag = re.sub(r"[^A-Za-z0-9]+", "_", clip.rsplit("|", 1)[-1]).strip("_") or "clip"
            path = folder / f"{c.name}__{tag}.usdc"
            if not path.is_file():
                write_import(c.file, path, clip=clip, name=c.name, overwrite=True)
            out.append(path)
    return out
