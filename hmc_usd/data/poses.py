"""Poses for the shared ``cmu_mb`` rig: CMU clips, random poses within per-joint limits, mirroring.

A pose is rig-level and character-independent:

* ``delta`` (J, 3, 3): each joint's *world-rotation change relative to its
  bind rotation*; the posed world rotation of joint j on any character is
  ``R_j = delta_j @ B_j`` (``B_j`` that character's bind rotation).  Joint
  heads follow their parents (:func:`hmc_usd.data.anny_chars.pose_world`),
  so each character keeps its own bone lengths.  This is the same
  world-rotation transfer the evaluation uses for UsdSkel ground truth.
* ``root`` (3,): the root (Hips) displacement from its bind position, in
  units of the character's bind hip height (Hips head y above the soles), so
  a short-legged character takes proportionally shorter steps.

The pose bank is every CMU clip retargeted once onto a reference Anny body
(:data:`REFERENCE`, ``average_man``) with
:func:`hmc_usd.data.retarget_motion.retarget_clip`, resampled to ``fps``,
and stored as ``<cache>/poses/v{FORMAT}_{fps}fps.npz``.  Clip families:

* ``cmu_classic/*.bvh`` (31-joint CMU and its 19-joint / Poser variants:
  the name maps of retarget_motion);
* ``cmu_iclone/<subject>/*.bvh`` (iClone ``CC_Base_*`` rig, 60 fps, cm):
  :data:`ICLONE_MAP` below.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

FORMAT = 1
REFERENCE = "average_man"
ROOT_TILT = np.radians(15.0)
MOTIONS_DIR = Path("/work/shared/data/motions")

# Anny cmu_mb joint → iClone CC3 joint (CMU subjects re-targeted to CC_Base_*).
ICLONE_MAP = {
    "Hips": "CC_Base_Hip",
    "LeftUpLeg": "CC_Base_L_Thigh", "LeftLeg": "CC_Base_L_Calf", "LeftFoot": "CC_Base_L_Foot",
    "LeftToeBase": "CC_Base_L_ToeBase",
    "RightUpLeg": "CC_Base_R_Thigh", "RightLeg": "CC_Base_R_Calf", "RightFoot": "CC_Base_R_Foot",
    "RightToeBase": "CC_Base_R_ToeBase",
    "LowerBack": "CC_Base_Waist", "Spine": "CC_Base_Spine01", "Spine1": "CC_Base_Spine02",
    "Neck": "CC_Base_NeckTwist01", "Neck1": "CC_Base_NeckTwist02", "Head": "CC_Base_Head",
    "LeftShoulder": "CC_Base_L_Clavicle", "LeftArm": "CC_Base_L_Upperarm", "LeftForeArm": "CC_Base_L_Forearm",
    "LeftHand": "CC_Base_L_Hand", "LeftFingerBase": "CC_Base_L_Mid1", "LeftHandFinger1": "CC_Base_L_Mid2",
    "LThumb": "CC_Base_L_Thumb1",
    "RightShoulder": "CC_Base_R_Clavicle", "RightArm": "CC_Base_R_Upperarm", "RightForeArm": "CC_Base_R_Forearm",
    "RightHand": "CC_Base_R_Hand", "RightFingerBase": "CC_Base_R_Mid1", "RightHandFinger1": "CC_Base_R_Mid2",
    "RThumb": "CC_Base_R_Thumb1",
}  # fmt: skip


def mirror_name(name: str) -> str:
    """Left ↔ right joint name (``LeftArm`` ↔ ``RightArm``, ``LHipJoint`` ↔ ``RHipJoint``)."""
    for a, b in (("Left", "Right"), ("Right", "Left")):
        if name.startswith(a):
            return b + name[len(a):]
    if len(name) > 1 and name[0] in "LR" and name[1].isupper():
        return ("R" if name[0] == "L" else "L") + name[1:]
    return name


def mirror_permutation(joint_names) -> np.ndarray:
    """(J,) int64: index of each joint's mirror (itself for central joints)."""
    names = list(joint_names)
    return np.array([names.index(mirror_name(n)) for n in names], np.int64)


_MIRROR = np.diag([-1.0, 1.0, 1.0])  # reflection across the x = 0 (sagittal) plane


def mirror_poses(delta: np.ndarray, root: np.ndarray, perm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Left/right mirror of poses.

    ``delta' [perm[j]] = M delta[j] M`` and ``root' = M root`` with
    ``M = diag(-1, 1, 1)``: on a left/right symmetric rig the posed joints are
    the mirror images of the original's.

    Parameters
    ----------
    delta : (..., J, 3, 3); root : (..., 3); perm : (J,) from :func:`mirror_permutation`
    """
    delta = np.asarray(delta)
    out = np.empty_like(delta)
    out[..., perm, :, :] = _MIRROR @ delta @ _MIRROR
    return out, np.asarray(root) * np.array([-1.0, 1.0, 1.0], dtype=np.asarray(root).dtype)


def clip_ids(motions_dir=MOTIONS_DIR) -> list:
    """All clip ids (``"cmu_classic/02_02"``, ``"cmu_iclone/001_01"``), sorted."""
    d = Path(motions_dir)
    ids = [f"cmu_classic/{p.stem}" for p in sorted((d / "cmu_classic").glob("*.bvh"))]
    ids += [f"cmu_iclone/{p.stem}" for p in sorted((d / "cmu_iclone").glob("*/*.bvh"))]
    return ids


def clip_path(clip_id: str, motions_dir=MOTIONS_DIR) -> Path:
    family, stem = clip_id.split("/")
    d = Path(motions_dir) / family
    return d / f"{stem}.bvh" if family == "cmu_classic" else d / stem.split("_")[0] / f"{stem}.bvh"


def name_map_for(clip) -> dict | None:
    """ICLONE_MAP for a CC_Base_* skeleton, else None (retarget_motion detects it)."""
    if any(n.startswith("CC_Base_") for n in clip.joint_names):
        names = set(clip.joint_names)
        return {a: b for a, b in ICLONE_MAP.items() if b in names}
    return None


def root_index(joint_names) -> int:
    """Index of ``Hips`` (the shared rig's root), else 0 (the first joint is a root in UsdSkel order)."""
    names = list(joint_names)
    return names.index("Hips") if "Hips" in names else 0


def hip_height(bind_world: np.ndarray, joint_names) -> float:
    """Bind root (Hips) head height above y = 0 (the soles), metres (≥ 1 cm)."""
    return max(float(np.asarray(bind_world)[root_index(joint_names), 1, 3]), 0.01)


def motion_to_pose(world: np.ndarray, bind_world: np.ndarray, joint_names) -> tuple[np.ndarray, np.ndarray]:
    """(T, J, 4, 4) posed world joints of a character → (delta (T, J, 3, 3), root (T, 3))."""
    world = np.asarray(world, np.float64)
    delta = world[..., :3, :3] @ np.swapaxes(bind_world[:, :3, :3], -1, -2)
    h = root_index(joint_names)
    root = (world[:, h, :3, 3] - bind_world[h, :3, 3]) / hip_height(bind_world, joint_names)
    return delta, root


def pose_to_world(delta: np.ndarray, root: np.ndarray, bind_world: np.ndarray, parents, joint_names) -> np.ndarray:
    """Posed world joint transforms (T, J, 4, 4) of a character for poses (T, J, 3, 3), (T, 3) (numpy)."""
    bind_world = np.asarray(bind_world, np.float64)
    delta = np.asarray(delta, np.float64)
    rot = delta @ bind_world[:, :3, :3]
    inv_bind = np.linalg.inv(bind_world)
    t_count, j_count = rot.shape[:2]
    w = np.zeros((t_count, j_count, 4, 4))
    w[..., :3, :3] = rot
    w[..., 3, 3] = 1.0
    h = root_index(joint_names)
    for j, p in enumerate(parents):
        if p < 0:
            w[:, j, :3, 3] = bind_world[j, :3, 3] + (np.asarray(root) * hip_height(bind_world, joint_names) if j == h else 0)
        else:
            m = w[:, p] @ inv_bind[p]
            w[:, j, :3, 3] = m[:, :3, :3] @ bind_world[j, :3, 3] + m[:, :3, 3]
    return w


def forward_world(delta: np.ndarray, root: np.ndarray, bind_world: np.ndarray, parents, hips: int,
                  hip_h: float) -> np.ndarray:
    """Posed world joint transforms (P, J, 4, 4) float64 for poses delta (P, J, 3, 3), root (P, 3).

    Same as :func:`pose_to_world` (heads follow parents), for a known root joint ``hips`` and hip height.
    """
    rot = np.asarray(delta, np.float64) @ bind_world[None, :, :3, :3]
    p_count, j_count = rot.shape[:2]
    w = np.zeros((p_count, j_count, 4, 4))
    w[..., :3, :3] = rot
    w[..., 3, 3] = 1.0
    heads = bind_world[:, :3, 3]
    for j, p in enumerate(parents):
        if p < 0:
            w[:, j, :3, 3] = heads[j] + (np.asarray(root, np.float64) * hip_h if j == hips else 0.0)
        else:
            # head_c = W_p B_p⁻¹ h_c  =  R_p B_pᵀ (h_c − h_p) + t_p
            off = bind_world[p, :3, :3].T @ (heads[j] - heads[p])
            w[:, j, :3, 3] = rot[:, p] @ off + w[:, p, :3, 3]
    return w


@dataclass(eq=False)
class PoseBank:
    """Poses of many clips on the shared rig.

    delta : (N, J, 3, 3) float32; root : (N, 3) float32; clip : (N,) int32 index into ``clips``;
    frame : (N,) int32 frame within the clip; clips : list[str] clip ids; joint_names : list[str];
    fps : float; info : dict per clip (frames, quality numbers).
    """

    delta: np.ndarray
    root: np.ndarray
    clip: np.ndarray
    frame: np.ndarray
    clips: list
    joint_names: list
    fps: float
    info: dict

    def __len__(self) -> int:
        return len(self.delta)

    def select(self, clip_ids) -> "PoseBank":
        """The poses of the given clips only (unknown ids are ignored)."""
        keep = [i for i, c in enumerate(self.clips) if c in set(clip_ids)]
        mask = np.isin(self.clip, keep)
        return PoseBank(self.delta[mask], self.root[mask], self.clip[mask], self.frame[mask], list(self.clips),
                        list(self.joint_names), self.fps, dict(self.info))

    def clip_frames(self, clip_id: str) -> np.ndarray:
        """Row indices of one clip, in frame order."""
        rows = np.flatnonzero(self.clip == self.clips.index(clip_id))
        return rows[np.argsort(self.frame[rows])]


def pose_bank_path(cache_dir=None, fps: float = 30.0) -> Path:
    from .characters import default_cache_dir

    return Path(cache_dir or default_cache_dir()) / "poses" / f"v{FORMAT}_{int(round(fps))}fps.npz"


def build_pose_bank(clips=None, fps: float = 30.0, motions_dir=MOTIONS_DIR, progress=None) -> PoseBank:
    """Retarget ``clips`` (default: all) onto the reference body; see module docstring."""
    from .anny_chars import make_body
    from .bvh import read_bvh
    from .retarget_motion import motion_quality, retarget_clip

    body = make_body(REFERENCE)
    clips = clip_ids(motions_dir) if clips is None else list(clips)
    deltas, roots, cl, fr, info, used = [], [], [], [], {}, []
    for clip_id in clips:
        bvh = read_bvh(clip_path(clip_id, motions_dir))
        motion = retarget_clip(bvh, body, name_map=name_map_for(bvh), fps=fps)
        d, r = motion_to_pose(motion.world, body.bind_world, body.joint_names)
        q = motion_quality(body, motion)
        info[clip_id] = {"frames": int(len(d)), **{k: q[k] for k in ("knee_hyperextension_deg", "hand_torso_min_dist",
                                                                       "root_travel_m")}}
        deltas.append(d.astype(np.float32))
        roots.append(r.astype(np.float32))
        cl.append(np.full(len(d), len(used), np.int32))
        fr.append(np.arange(len(d), dtype=np.int32))
        used.append(clip_id)
        if progress:
            progress(clip_id, len(d))
    return PoseBank(np.concatenate(deltas), np.concatenate(roots), np.concatenate(cl), np.concatenate(fr), used,
                    list(body.joint_names), float(fps), info)


def save_pose_bank(bank: PoseBank, path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = dict(delta=bank.delta, root=bank.root, clip=bank.clip, frame=bank.frame,
                  clips=np.asarray(bank.clips), joint_names=np.asarray(bank.joint_names),
                  fps=np.asarray(bank.fps), info=np.asarray(json.dumps(bank.info, sort_keys=True)))
    from .characters import write_npz

    write_npz(path, arrays)


def load_pose_bank(path=None, build: bool = True, fps: float = 30.0) -> PoseBank:
    """Load the pose bank (building and saving it first when missing and ``build``)."""
    path = Path(path) if path else pose_bank_path(fps=fps)
    if not path.is_file():
        if not build:
            raise FileNotFoundError(f"no pose bank at {path}; run `hmc-usd data build`")
        save_pose_bank(build_pose_bank(fps=fps), path)
    with np.load(path, allow_pickle=False) as z:
        return PoseBank(z["delta"], z["root"], z["clip"], z["frame"], [str(c) for c in z["clips"]],
                        [str(n) for n in z["joint_names"]], float(z["fps"]), json.loads(str(z["info"])))


# ---------------------------------------------------------------- random poses


def local_rotvecs(delta: np.ndarray, bind_world: np.ndarray, parents) -> np.ndarray:
    """(N, J, 3) rotation vectors of each joint's local rotation change in its own bone frame.

    ``Q_j = B_jᵀ R_pᵀ... `` precisely: posed local ``L_j = R_pᵀ R_j``, rest local
    ``L⁰_j = B_pᵀ B_j``, ``Q_j = L⁰_jᵀ L_j`` (root: ``B_rᵀ R_r``).
    """
    b = np.asarray(bind_world, np.float64)[:, :3, :3]
    r = np.asarray(delta, np.float64) @ b
    n, j_count = r.shape[:2]
    q = np.empty((n, j_count, 3, 3))
    for j, p in enumerate(parents):
        if p < 0:
            q[:, j] = b[j].T @ r[:, j]
        else:
            rest_local = b[p].T @ b[j]
            q[:, j] = rest_local.T @ (np.swapaxes(r[:, p], -1, -2) @ r[:, j])
    return Rotation.from_matrix(q.reshape(-1, 3, 3)).as_rotvec().reshape(n, j_count, 3)


def delta_from_local(rotvecs: np.ndarray, bind_world: np.ndarray, parents) -> np.ndarray:
    """Inverse of :func:`local_rotvecs`: (N, J, 3) local rotvecs → (N, J, 3, 3) world deltas."""
    b = np.asarray(bind_world, np.float64)[:, :3, :3]
    n, j_count = rotvecs.shape[:2]
    q = Rotation.from_rotvec(np.asarray(rotvecs).reshape(-1, 3)).as_matrix().reshape(n, j_count, 3, 3)
    r = np.empty_like(q)
    for j, p in enumerate(parents):
        r[:, j] = b[j] @ q[:, j] if p < 0 else r[:, p] @ (b[p].T @ b[j]) @ q[:, j]
    return r @ np.swapaxes(b, -1, -2)[None]


@dataclass(frozen=True)
class JointLimits:
    """Per-joint box limits on the local rotation vector (bone frame), radians.

    lo, hi : (J, 3); measured on the training clips (2nd / 98th percentiles),
    the root left free in yaw (sampled separately).
    """

    lo: np.ndarray
    hi: np.ndarray

    @classmethod
    def from_bank(cls, bank: PoseBank, bind_world: np.ndarray, parents, stride: int = 4,
                  q: tuple = (2.0, 98.0)) -> "JointLimits":
        rv = local_rotvecs(bank.delta[::stride], bind_world, parents)
        return cls(np.percentile(rv, q[0], axis=0), np.percentile(rv, q[1], axis=0))


def random_poses(rng: np.random.Generator, n: int, limits: JointLimits, bind_world: np.ndarray, parents,
                 joint_names) -> tuple[np.ndarray, np.ndarray]:
    """``n`` random poses: local rotvecs uniform within ``limits`` per joint (root: its limits
    for tilt, uniform yaw), root at its bind position.  Returns delta (n, J, 3, 3), root (n, 3)."""
    j_count = len(parents)
    rv = rng.uniform(limits.lo, limits.hi, size=(n, j_count, 3))
    root_j = [j for j, p in enumerate(parents) if p < 0]
    for j in root_j:
        rv[:, j] = 0.0
    delta = delta_from_local(rv, bind_world, parents)
    yaw = Rotation.from_euler("y", rng.uniform(-np.pi, np.pi, (n, 1))).as_matrix()
    tilt = Rotation.from_euler("xz", rng.uniform(-ROOT_TILT, ROOT_TILT, (n, 2))).as_matrix()
    delta = (yaw @ tilt)[:, None] @ delta
    return delta, np.zeros((n, 3))
