"""A small BVH (Biovision hierarchy) reader and forward kinematics (numpy).

BVH conventions used here (the common reading, matching CMU/MotionBuilder
exports):

* Each joint's local transform is ``T(offset + position channels) @ R`` where
  ``R`` is the product of the rotation channels *in the order they are
  listed*, e.g. ``CHANNELS 3 Zrotation Xrotation Yrotation`` gives
  ``R = Rz(z) @ Rx(x) @ Ry(y)`` (column-vector convention, angles in degrees).
* World transforms chain from the root: ``W_j = W_parent(j) @ L_j``.
* The rest pose is all rotation channels zero (offsets only).

Units are whatever the file uses (CMU files: inches×k or centimetres); the
reader does not rescale.  ``End Site`` blocks are kept as ``end_sites`` (the
offset of the end point in the parent joint's frame), not as joints.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hmc_usd.errors import bad_input

_AXIS = {"X": 0, "Y": 1, "Z": 2}


@dataclass(frozen=True)
class BvhClip:
    """One parsed BVH file.

    Attributes
    ----------
    joint_names : list[str]
        Length J, in file (depth-first) order; parents come before children.
    parents : (J,) int64
        Parent index per joint, -1 for the root.
    offsets : (J, 3) float64
        Joint offset from its parent, in the parent's frame (file units).
    end_sites : dict[int, (3,) float64]
        Joint index → offset of its End Site, for joints that have one.
    rotation_orders : list[str]
        Per joint, the rotation channel order as listed, e.g. ``"ZXY"``
        (``""`` for a joint without rotation channels).
    frame_time : float
        Seconds per frame.
    rotations : (T, J, 3, 3) float64
        Local rotation matrices per frame.
    translations : (T, J, 3) float64
        Local translation per frame (offset plus any position channels).
    """

    joint_names: list
    parents: np.ndarray
    offsets: np.ndarray
    end_sites: dict
    rotation_orders: list
    frame_time: float
    rotations: np.ndarray
    translations: np.ndarray

    @property
    def frame_count(self) -> int:
        return int(self.rotations.shape[0])

    @property
    def root_translations(self) -> np.ndarray:
        """(T, 3) float64: the root's local (= world) translation per frame."""
        return self.translations[:, 0]

    def index(self, name: str) -> int:
        """Index of joint ``name`` (KeyError naming the known joints otherwise)."""
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise KeyError(f"joint {name!r} not in BVH ({', '.join(self.joint_names)})") from None


def axis_rotation(axis: str, degrees: np.ndarray) -> np.ndarray:
    """Rotation matrices about a principal axis.

    Parameters
    ----------
    axis : "X", "Y" or "Z"
    degrees : (...,) float

    Returns
    -------
    (..., 3, 3) float64, column-vector convention (``R @ p``).
    """
    a = np.radians(np.asarray(degrees, dtype=np.float64))
    c, s = np.cos(a), np.sin(a)
    out = np.zeros(a.shape + (3, 3))
    i = _AXIS[axis]
    j, k = (i + 1) % 3, (i + 2) % 3
    out[..., i, i] = 1.0
    out[..., j, j] = c
    out[..., k, k] = c
    out[..., k, j] = s
    out[..., j, k] = -s
    return out


def _tokens(text: str):
    for line_no, line in enumerate(text.splitlines(), start=1):
        for tok in line.split():
            yield line_no, tok


def parse_bvh(text: str, path: str | None = None) -> BvhClip:
    """Parse BVH text into a :class:`BvhClip`.

    Raises :class:`~hmc_usd.errors.BadInputError` naming ``path`` and the line
    for malformed input.
    """
    toks = list(_tokens(text))
    pos = 0

    def fail(problem: str):
        line = toks[min(pos, len(toks) - 1)][0] if toks else 0
        return bad_input(f"BVH line {line}: {problem}", path)

    def take() -> str:
        nonlocal pos
        if pos >= len(toks):
            raise fail("unexpected end of file")
        pos += 1
        return toks[pos - 1][1]

    def expect(word: str):
        tok = take()
        if tok.upper() != word.upper():
            raise fail(f"expected {word!r}, got {tok!r}")

    def number() -> float:
        tok = take()
        try:
            return float(tok)
        except ValueError:
            raise fail(f"expected a number, got {tok!r}") from None

    names, parents, offsets, channels, end_sites = [], [], [], [], {}

    def joint(parent: int):
        names.append(take())
        me = len(names) - 1
        parents.append(parent)
        expect("{")
        offsets.append(None)
        channels.append([])
        while True:
            tok = take()
            up = tok.upper()
            if up == "OFFSET":
                offsets[me] = [number(), number(), number()]
            elif up == "CHANNELS":
                n = int(number())
                channels[me] = [take() for _ in range(n)]
            elif up == "JOINT":
                joint(me)
            elif up == "END":
                expect("Site")
                expect("{")
                expect("OFFSET")
                end_sites[me] = np.array([number(), number(), number()])
                expect("}")
            elif up == "}":
                break
            else:
                raise fail(f"unexpected token {tok!r} in joint {names[me]!r}")
        if offsets[me] is None:
            raise fail(f"joint {names[me]!r} has no OFFSET")

    expect("HIERARCHY")
    expect("ROOT")
    joint(-1)
    if pos < len(toks) and toks[pos][1].upper() == "ROOT":
        raise fail("several ROOT joints are not supported")
    expect("MOTION")
    expect("Frames:")
    frame_count = int(number())
    tok = take()
    if tok.upper() == "FRAME":
        expect("Time:")
    elif tok.upper() != "FRAMETIME:":
        raise fail(f"expected 'Frame Time:', got {tok!r}")
    frame_time = number()
    if not frame_time > 0:
        raise fail(f"frame time must be positive, got {frame_time}")

    n_channels = sum(len(c) for c in channels)
    try:
        values = np.array([float(t) for _, t in toks[pos:]], dtype=np.float64)
    except ValueError:
        raise fail("non-numeric value in MOTION data") from None
    if values.size < frame_count * n_channels:
        raise bad_input(
            f"BVH has {values.size} motion values, expected {frame_count} frames × {n_channels} channels",
            path,
        )
    motion = values[: frame_count * n_channels].reshape(frame_count, n_channels)

    j_count = len(names)
    off = np.asarray(offsets, dtype=np.float64)
    rotations = np.broadcast_to(np.eye(3), (frame_count, j_count, 3, 3)).copy()
    translations = np.broadcast_to(off, (frame_count, j_count, 3)).copy()
    orders = []
    col = 0
    for j, chans in enumerate(channels):
        order = ""
        for ch in chans:
            kind = ch[1:].lower()
            ax = ch[0].upper()
            if ax not in _AXIS or kind not in ("position", "rotation"):
                raise bad_input(f"BVH joint {names[j]!r}: unknown channel {ch!r}", path)
            if kind == "position":
                translations[:, j, _AXIS[ax]] += motion[:, col]
            else:
                # Listed order = multiplication order (intrinsic rotations).
                rotations[:, j] = rotations[:, j] @ axis_rotation(ax, motion[:, col])
                order += ax
            col += 1
        orders.append(order)

    return BvhClip(
        joint_names=names,
        parents=np.asarray(parents, dtype=np.int64),
        offsets=off,
        end_sites=end_sites,
        rotation_orders=orders,
        frame_time=float(frame_time),
        rotations=rotations,
        translations=translations,
    )


def read_bvh(path) -> BvhClip:
    """Read a BVH file (see :func:`parse_bvh`)."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise bad_input(f"cannot read BVH: {exc.strerror}", str(p)) from None
    return parse_bvh(text, str(p))


def local_matrices(rotations: np.ndarray, translations: np.ndarray) -> np.ndarray:
    """Assemble 4×4 local transforms.

    Parameters
    ----------
    rotations : (..., 3, 3) float
    translations : (..., 3) float

    Returns
    -------
    (..., 4, 4) float64
    """
    r = np.asarray(rotations, dtype=np.float64)
    out = np.zeros(r.shape[:-2] + (4, 4))
    out[..., :3, :3] = r
    out[..., :3, 3] = translations
    out[..., 3, 3] = 1.0
    return out


def forward_kinematics(parents: np.ndarray, local: np.ndarray) -> np.ndarray:
    """World transforms from local ones, ``W_j = W_parent @ L_j``.

    Parameters
    ----------
    parents : (J,) int, parents before children, -1 for roots
    local : (..., J, 4, 4) float

    Returns
    -------
    world : (..., J, 4, 4) float64
    """
    par = np.asarray(parents)
    loc = np.asarray(local, dtype=np.float64)
    world = np.empty_like(loc)
    for j, p in enumerate(par):
        if p >= j:
            raise ValueError(f"joint {j} comes before its parent {p}")
        world[..., j, :, :] = loc[..., j, :, :] if p < 0 else world[..., p, :, :] @ loc[..., j, :, :]
    return world


def clip_world(clip: BvhClip, frames=None) -> np.ndarray:
    """World joint transforms of a clip, (T, J, 4, 4) float64 (file units)."""
    rot = clip.rotations if frames is None else clip.rotations[frames]
    tr = clip.translations if frames is None else clip.translations[frames]
    return forward_kinematics(clip.parents, local_matrices(rot, tr))


def rest_world(clip: BvhClip) -> np.ndarray:
    """World joint transforms of the rest pose (zero rotations), (J, 4, 4)."""
    return forward_kinematics(clip.parents, local_matrices(np.broadcast_to(np.eye(3), clip.offsets.shape[:1] + (3, 3)), clip.offsets))
