"""glTF 2.0 characters as numpy arrays: nodes, skins, meshes, clips, and the file's own skinning.

The container is read here (the GLB header and chunks, the JSON with :mod:`json`, buffers
from the binary chunk, data URIs or files beside it), not pygltflib, whose dataclasses-json
decoding is three orders of magnitude slower on files with many clips (docs/experiments.md).  This module turns accessors into arrays and evaluates what a glTF viewer shows: node transforms at a time
(``LINEAR`` / ``STEP`` / ``CUBICSPLINE`` samplers, quaternions slerped), world matrices, and
posed vertices by the spec's skinning, ``jointMatrix[j] = world(skin.joints[j]) ·
inverseBindMatrices[j]`` with the skinned mesh node's own transform ignored; an unskinned
mesh follows its node's world matrix.  It is the reference :mod:`hmc_usd.usd.from_gltf`
is checked against.

Matrices are column-vector ``(4, 4)`` float64 (``p' = M @ p``) as in glTF; positions are
in the file's units (metres by the spec), +Y up.  Morph targets are not read (a mesh with
them raises); only triangle primitives (``mode`` 4) are.

Errors are :class:`ValueError` with the problem; :func:`read_gltf` names the file.
"""

from __future__ import annotations

import base64
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

_COMPONENT = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_NORM = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0}


@dataclass(frozen=True)
class Node:
    """One glTF node: its name, parent index (-1 for a root) and rest TRS (local)."""

    name: str
    parent: int
    translation: np.ndarray  # (3,)
    rotation: np.ndarray  # (4,) x, y, z, w
    scale: np.ndarray  # (3,)
    matrix: np.ndarray | None = None  # (4, 4) when the node gives a matrix instead of TRS


@dataclass(frozen=True)
class Skin:
    """A glTF skin: its joint nodes and their inverse bind matrices ``(J, 4, 4)``."""

    name: str
    joints: np.ndarray  # (J,) node indices
    inverse_bind: np.ndarray  # (J, 4, 4)


@dataclass(frozen=True)
class Piece:
    """One triangle primitive of a mesh node.

    ``points`` ``(n, 3)`` are in the mesh's space; ``joints`` ``(n, k)`` index
    ``skins[skin].joints`` and ``weights`` ``(n, k)`` are as stored (``k`` = 4 per set);
    both are ``None`` for an unskinned piece, which follows node ``node``.
    """

    name: str
    node: int
    skin: int | None
    points: np.ndarray
    faces: np.ndarray  # (m, 3) int
    joints: np.ndarray | None
    weights: np.ndarray | None


@dataclass(frozen=True)
class Channel:
    node: int
    path: str  # translation | rotation | scale
    times: np.ndarray  # (k,) seconds
    values: np.ndarray  # (k, c), or (k, 3, c) for CUBICSPLINE (in-tangent, value, out-tangent)
    interpolation: str


@dataclass(frozen=True)
class Clip:
    """One glTF animation: its channels and time range in seconds."""

    name: str
    channels: tuple
    start: float
    end: float


@dataclass(frozen=True)
class GltfCharacter:
    """Everything of a glTF file that poses its meshes."""

    path: str
    nodes: tuple
    roots: tuple  # node indices of the scene's roots
    skins: tuple
    pieces: tuple
    clips: tuple
    generator: str = ""
    meta: dict = field(default_factory=dict)

    @property
    def node_count(self) -> int:
        return len(self.nodes)


# -- reading ---------------------------------------------------------------------------------


class _Doc:
    """The glTF JSON as attribute access over dicts (``doc.nodes[i]["children"]`` …), plus the GLB binary chunk."""

    def __init__(self, js: dict, blob: bytes | None):
        self.js, self.blob = js, blob

    def __getattr__(self, key):
        return self.js.get(key, [] if key.endswith("s") else None)


def _load(path: Path) -> _Doc:
    import json
    import struct

    data = path.read_bytes()
    if data[:4] == b"glTF":
        if len(data) < 20:
            raise ValueError("truncated GLB header")
        _magic, version, length = struct.unpack_from("<4sII", data, 0)
        if version != 2:
            raise ValueError(f"GLB version {version} (only 2 is read)")
        off, js, blob = 12, None, None
        while off + 8 <= min(length, len(data)):
            size, kind = struct.unpack_from("<II", data, off)
            chunk = data[off + 8:off + 8 + size]
            if len(chunk) < size:
                raise ValueError("truncated GLB chunk")
            if kind == 0x4E4F534A and js is None:  # JSON
                js = json.loads(chunk.decode("utf-8"))
            elif kind == 0x004E4942 and blob is None:  # BIN
                blob = bytes(chunk)
            off += 8 + size + (-size % 4)
        if js is None:
            raise ValueError("GLB without a JSON chunk")
        return _Doc(js, blob)
    try:
        js = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"neither GLB nor glTF JSON ({type(exc).__name__})") from None
    if not isinstance(js, dict):
        raise ValueError("the glTF JSON is not an object")
    return _Doc(js, None)


def _buffers(g: _Doc, path: Path) -> list:
    out = []
    for i, buf in enumerate(g.buffers):
        uri = buf.get("uri")
        if uri is None:
            if g.blob is None:
                raise ValueError(f"buffer {i} has no uri and the file has no binary chunk")
            out.append(g.blob)
        elif uri.startswith("data:"):
            out.append(base64.b64decode(uri.split(",", 1)[1]))
        else:
            from urllib.parse import unquote

            file = path.parent / unquote(uri)
            if not file.is_file():
                raise ValueError(f"buffer {i} refers to {uri!r}, which is not a file next to it")
            out.append(file.read_bytes())
    return out


def _accessor(g: _Doc, buffers, index: int) -> np.ndarray:
    """Accessor ``index`` as an ``(count, width)`` array (normalised integers as floats in [0, 1] / [-1, 1])."""
    acc = g.accessors[index]
    ctype, count = acc["componentType"], acc["count"]
    dtype = np.dtype(_COMPONENT[ctype]).newbyteorder("<")
    width = _WIDTH[acc["type"]]
    if acc.get("bufferView") is not None:
        view = g.bufferViews[acc["bufferView"]]
        data = buffers[view["buffer"]]
        start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
        stride = view.get("byteStride") or dtype.itemsize * width
        if start + stride * (count - 1) + dtype.itemsize * width > len(data):
            raise ValueError(f"accessor {index} runs past the end of its buffer")
        if stride == dtype.itemsize * width:
            arr = np.frombuffer(data, dtype=dtype, count=count * width, offset=start).reshape(count, width)
        else:
            rows = np.lib.stride_tricks.as_strided(
                np.frombuffer(data, dtype=np.uint8, offset=start),
                shape=(count, dtype.itemsize * width), strides=(stride, 1))
            arr = np.ascontiguousarray(rows).view(dtype).reshape(count, width)
        arr = arr.copy()
    else:
        arr = np.zeros((count, width), dtype=dtype)
    sp = acc.get("sparse")
    if sp is not None:
        iv, vv = g.bufferViews[sp["indices"]["bufferView"]], g.bufferViews[sp["values"]["bufferView"]]
        idx = np.frombuffer(buffers[iv["buffer"]], dtype=np.dtype(_COMPONENT[sp["indices"]["componentType"]]),
                            count=sp["count"], offset=iv.get("byteOffset", 0) + sp["indices"].get("byteOffset", 0))
        vals = np.frombuffer(buffers[vv["buffer"]], dtype=dtype, count=sp["count"] * width,
                             offset=vv.get("byteOffset", 0) + sp["values"].get("byteOffset", 0))
        arr[idx.astype(np.int64)] = vals.reshape(sp["count"], width)
    if acc.get("normalized") and ctype in _NORM:
        return np.maximum(arr.astype(np.float64) / _NORM[ctype], -1.0)
    return arr


def read_gltf(path) -> GltfCharacter:
    """Read a ``.glb`` / ``.gltf`` file into a :class:`GltfCharacter`.

    Raises ``ValueError("<path>: <problem>")`` for a file that is not glTF 2.0 or uses what
    this reader does not (morph targets, non-triangle primitives, a skin without joints).
    """
    path = Path(path)
    try:
        g = _load(path)
        version = str((g.asset or {}).get("version", ""))
        if not version.startswith("2"):
            raise ValueError(f"not a glTF 2.0 file (asset version {version or 'missing'})")
        return _character(g, path)
    except OSError as exc:
        raise ValueError(f"{path}: cannot read it ({exc.strerror})") from None
    except (IndexError, KeyError, TypeError, AttributeError) as exc:
        raise ValueError(f"{path}: malformed glTF ({type(exc).__name__}: {exc})") from None
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def _character(g: _Doc, path: Path) -> GltfCharacter:
    buffers = _buffers(g, path)
    parent = np.full(len(g.nodes), -1, dtype=np.int64)
    for i, n in enumerate(g.nodes):
        for c in n.get("children", []):
            if parent[c] != -1 or c == i:
                raise ValueError(f"node {c} has two parents")
            parent[c] = i
    nodes = []
    for i, n in enumerate(g.nodes):
        m = None
        if n.get("matrix") is not None and not np.allclose(n["matrix"], np.eye(4).ravel()):
            m = np.asarray(n["matrix"], dtype=np.float64).reshape(4, 4).T  # column-major in the file
        nodes.append(Node(
            name=n.get("name") or f"node{i}", parent=int(parent[i]),
            translation=np.asarray(n.get("translation", [0, 0, 0]), np.float64),
            rotation=np.asarray(n.get("rotation", [0, 0, 0, 1]), np.float64),
            scale=np.asarray(n.get("scale", [1, 1, 1]), np.float64),
            matrix=m))
    scenes = g.scenes
    scene = scenes[g.scene or 0] if scenes else None
    roots = tuple(scene["nodes"]) if scene and scene.get("nodes") else tuple(int(i) for i in np.flatnonzero(parent < 0))

    skins = []
    for k, s in enumerate(g.skins):
        joints = np.asarray(s.get("joints", []), dtype=np.int64)
        if joints.size == 0:
            raise ValueError(f"skin {k} has no joints")
        if s.get("inverseBindMatrices") is not None:
            ibm = _accessor(g, buffers, s["inverseBindMatrices"]).astype(np.float64).reshape(-1, 4, 4).transpose(0, 2, 1)
        else:
            ibm = np.repeat(np.eye(4)[None], len(joints), axis=0)
        skins.append(Skin(name=s.get("name") or f"skin{k}", joints=joints, inverse_bind=ibm))

    pieces = []
    for i, n in enumerate(g.nodes):
        if n.get("mesh") is None:
            continue
        mesh = g.meshes[n["mesh"]]
        mname = mesh.get("name") or n.get("name") or f"mesh{n['mesh']}"
        prims = mesh.get("primitives", [])
        for p_i, prim in enumerate(prims):
            mode = prim.get("mode", 4)
            if mode != 4:
                raise ValueError(f"mesh {mname} primitive {p_i}: mode {mode} (only triangles are read)")
            if prim.get("targets"):
                raise ValueError(f"mesh {mname}: morph targets are not supported")
            attrs = prim["attributes"]
            pts = _accessor(g, buffers, attrs["POSITION"]).astype(np.float64)
            if prim.get("indices") is not None:
                faces = _accessor(g, buffers, prim["indices"]).astype(np.int64).reshape(-1, 3)
            else:
                faces = np.arange(len(pts) - len(pts) % 3, dtype=np.int64).reshape(-1, 3)
            if faces.size and (faces.min() < 0 or faces.max() >= len(pts)):
                raise ValueError(f"mesh {mname}: a face index beyond its {len(pts)} vertices")
            joints = weights = None
            skin = n.get("skin")
            if skin is not None and "JOINTS_0" in attrs and "WEIGHTS_0" in attrs:
                sets = [k for k in range(8) if f"JOINTS_{k}" in attrs and f"WEIGHTS_{k}" in attrs]
                joints = np.concatenate([_accessor(g, buffers, attrs[f"JOINTS_{k}"]).astype(np.int64) for k in sets], 1)
                weights = np.concatenate([_accessor(g, buffers, attrs[f"WEIGHTS_{k}"]).astype(np.float64)
                                          for k in sets], 1)
                if joints.max(initial=0) >= len(skins[skin].joints):
                    raise ValueError(f"mesh {mname}: a joint index beyond skin {skin}'s joints")
            name = f"{mname}_{p_i}" if len(prims) > 1 else mname
            pieces.append(Piece(name=name, node=i, skin=skin if joints is not None else None,
                                points=pts, faces=faces, joints=joints, weights=weights))
    if not pieces:
        raise ValueError("no mesh")

    clips = []
    for a_i, anim in enumerate(g.animations):
        channels = []
        for ch in anim.get("channels", []):
            tgt = ch.get("target", {})
            if tgt.get("node") is None or tgt.get("path") not in ("translation", "rotation", "scale"):
                continue  # morph weights and pointer targets do not pose a mesh we read
            smp = anim["samplers"][ch["sampler"]]
            times = _accessor(g, buffers, smp["input"]).astype(np.float64).ravel()
            vals = _accessor(g, buffers, smp["output"]).astype(np.float64)
            interp = smp.get("interpolation", "LINEAR")
            if interp not in ("LINEAR", "STEP", "CUBICSPLINE"):
                raise ValueError(f"animation {a_i}: interpolation {interp!r}")
            if len(times) == 0:
                continue
            vals = vals.reshape(len(times), 3, -1) if interp == "CUBICSPLINE" else vals.reshape(len(times), -1)
            channels.append(Channel(node=int(tgt["node"]), path=tgt["path"], times=times, values=vals,
                                    interpolation=interp))
        if not channels:
            continue
        start = min(float(c.times[0]) for c in channels)
        end = max(float(c.times[-1]) for c in channels)
        clips.append(Clip(name=anim.get("name") or f"animation_{a_i}", channels=tuple(channels), start=start, end=end))
    return GltfCharacter(path=str(path), nodes=tuple(nodes), roots=roots, skins=tuple(skins), pieces=tuple(pieces),
                         clips=tuple(clips), generator=str((g.asset or {}).get("generator", "")))


# -- evaluation ------------------------------------------------------------------------------


def _slerp(q0: np.ndarray, q1: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Row-wise slerp of ``(n, 4)`` unit quaternions at ``(n,)`` fractions (the shorter arc)."""
    d = np.sum(q0 * q1, axis=1)
    q1 = np.where(d[:, None] < 0, -q1, q1)
    d = np.abs(d)
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    sin = np.sin(theta)
    near = d > 0.9995
    safe = np.where(near, 1.0, sin)
    a = np.where(near, 1 - u, np.sin((1 - u) * theta) / safe)
    b = np.where(near, u, np.sin(u * theta) / safe)
    q = a[:, None] * q0 + b[:, None] * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def sample_channel(ch: Channel, t):
    """The channel's value at time(s) ``t`` (seconds), clamped to its keys; rotations unit ``(x, y, z, w)``.

    ``t`` a number → ``(c,)``; an array ``(n,)`` → ``(n, c)``.
    """
    scalar = np.ndim(t) == 0
    t = np.atleast_1d(np.asarray(t, dtype=np.float64))
    times = ch.times
    cubic = ch.interpolation == "CUBICSPLINE"
    vals = ch.values[:, 1] if cubic else ch.values
    if len(times) == 1:
        out = np.repeat(vals[:1], len(t), axis=0)
    else:
        k = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2)
        t0, t1 = times[k], times[k + 1]
        span = t1 - t0
        u = np.clip(np.where(span > 0, (t - t0) / np.where(span > 0, span, 1.0), 0.0), 0.0, 1.0)
        if ch.interpolation == "STEP":
            out = np.where((u >= 1.0)[:, None], vals[k + 1], vals[k])
        elif cubic:
            dt = span[:, None]
            p0, m0 = ch.values[k, 1], ch.values[k, 2] * dt
            p1, m1 = ch.values[k + 1, 1], ch.values[k + 1, 0] * dt
            u1 = u[:, None]
            u2, u3 = u1 * u1, u1 * u1 * u1
            out = (2 * u3 - 3 * u2 + 1) * p0 + (u3 - 2 * u2 + u1) * m0 + (-2 * u3 + 3 * u2) * p1 + (u3 - u2) * m1
        elif ch.path == "rotation":
            out = _slerp(vals[k], vals[k + 1], u)
        else:
            out = (1 - u)[:, None] * vals[k] + u[:, None] * vals[k + 1]
    if ch.path == "rotation":
        out = out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-300)
    return out[0] if scalar else out


def quat_matrix(q: np.ndarray) -> np.ndarray:
    """``(..., 4)`` unit quaternions ``(x, y, z, w)`` → ``(..., 3, 3)`` rotation matrices."""
    q = np.asarray(q, dtype=np.float64)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    m = np.empty(q.shape[:-1] + (3, 3))
    m[..., 0, 0] = 1 - 2 * (y * y + z * z)
    m[..., 0, 1] = 2 * (x * y - z * w)
    m[..., 0, 2] = 2 * (x * z + y * w)
    m[..., 1, 0] = 2 * (x * y + z * w)
    m[..., 1, 1] = 1 - 2 * (x * x + z * z)
    m[..., 1, 2] = 2 * (y * z - x * w)
    m[..., 2, 0] = 2 * (x * z - y * w)
    m[..., 2, 1] = 2 * (y * z + x * w)
    m[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return m


def trs_matrix(t: np.ndarray, q: np.ndarray, s: np.ndarray) -> np.ndarray:
    """``T · R · S`` as ``(..., 4, 4)`` column-vector matrices from ``(..., 3)``, ``(..., 4)``, ``(..., 3)``."""
    t, q, s = (np.asarray(x, dtype=np.float64) for x in (t, q, s))
    m = np.zeros(t.shape[:-1] + (4, 4))
    m[..., :3, :3] = quat_matrix(q) * s[..., None, :]
    m[..., :3, 3] = t
    m[..., 3, 3] = 1.0
    return m


def local_trs_frames(char: GltfCharacter, clip: Clip | None, times) -> tuple:
    """``(T, Q, S)`` of every node at each of ``times``: ``(F, N, 3)``, ``(F, N, 4)``, ``(F, N, 3)``.

    Rest values where not animated; a node given by a matrix holds its rest TRS here
    (:func:`local_matrices` puts its matrix back).
    """
    times = np.atleast_1d(np.asarray(times, dtype=np.float64))
    f = len(times)
    tt = np.repeat(np.array([n.translation for n in char.nodes])[None], f, axis=0)
    qq = np.repeat(np.array([n.rotation for n in char.nodes])[None], f, axis=0)
    ss = np.repeat(np.array([n.scale for n in char.nodes])[None], f, axis=0)
    if clip is not None:
        dst = {"translation": tt, "rotation": qq, "scale": ss}
        for ch in clip.channels:
            if char.nodes[ch.node].matrix is None:
                dst[ch.path][:, ch.node] = sample_channel(ch, times)
    return tt, qq, ss


def local_matrices(char: GltfCharacter, clip: Clip | None = None, t=0.0) -> np.ndarray:
    """Local matrices of every node at time ``t`` of ``clip`` (rest where not animated; a node
    given by a matrix keeps it, as glTF does not animate such nodes): ``(N, 4, 4)`` for a number
    ``t``, ``(F, N, 4, 4)`` for ``(F,)`` times."""
    out = trs_matrix(*local_trs_frames(char, clip, t))
    for i, n in enumerate(char.nodes):
        if n.matrix is not None:
            out[:, i] = n.matrix
    return out[0] if np.ndim(t) == 0 else out


def world_matrices(char: GltfCharacter, local: np.ndarray) -> np.ndarray:
    """``(..., N, 4, 4)`` world matrices from local ones (parents first, any node order in the file)."""
    world = np.full_like(local, np.nan)
    done = np.zeros(char.node_count, dtype=bool)

    def visit(i):
        if done[i]:
            return world[..., i, :, :]
        p = char.nodes[i].parent
        world[..., i, :, :] = local[..., i, :, :] if p < 0 else visit(p) @ local[..., i, :, :]
        done[i] = True
        return world[..., i, :, :]

    for i in range(char.node_count):
        visit(i)
    return world


def posed_points(char: GltfCharacter, clip: Clip | None = None, t: float = 0.0) -> list:
    """Each piece's ``(n, 3)`` world positions at time ``t`` of ``clip`` (``None``: the rest pose).

    Skinned pieces by the glTF spec (weights as stored, not renormalised; the mesh node's
    transform ignored), unskinned pieces by their node's world matrix.
    """
    world = world_matrices(char, local_matrices(char, clip, t))
    out = []
    for p in char.pieces:
        hom = np.c_[p.points, np.ones(len(p.points))]
        if p.skin is None:
            out.append((hom @ world[p.node].T)[:, :3])
            continue
        skin = char.skins[p.skin]
        jm = world[skin.joints] @ skin.inverse_bind  # (J, 4, 4)
        acc = np.zeros((len(p.points), 3))
        for k in range(p.joints.shape[1]):
            w = p.weights[:, k]
            m = jm[p.joints[:, k]]  # (n, 4, 4)
            acc += w[:, None] * np.einsum("nij,nj->ni", m[:, :3, :], hom)
        out.append(acc)
    return out


def clip_frames(clip: Clip, fps: float) -> np.ndarray:
    """Integer frames ``f`` (time ``f / fps``) that cover the clip: from its first key to its last.

    Key times within a thousandth of a frame of a frame are that frame (float32 key times: a clip
    ending at 1.0666667 s is 32 frames at 30 fps, not 33).
    """
    first = int(np.floor(clip.start * fps + 1e-3))
    last = int(np.ceil(clip.end * fps - 1e-3))
    return np.arange(first, max(last, first) + 1)
