"""Write a retarget result as new USD layers of ``over``s (the input is never modified).

Layers written by :func:`write_result`
--------------------------------------
``out_path`` (the *points* layer)
    For every target Mesh (``TargetCharacter.meshes``) an ``over`` holding
    time-sampled ``points`` and ``extent`` per time code (mesh-local space),
    the top-k part skinning as ``primvars:hmc:partIndices`` /
    ``primvars:hmc:partWeights`` (vertex interpolation, elementSize k) with the
    ``HmcPartSkinningAPI`` applied, a value block on stale authored
    ``normals`` / ``primvars:normals`` (renderers then derive normals from the
    deformed topology; recomputing faceted/face-varying normals per frame
    would guess at the artist's hard edges), and ``instanceable = false`` on
    every instance root above a target mesh.
``rig_path`` (``rig=True``; default ``<out stem>.rig<ext>``)
    The same animation as a UsdSkel rig: the target root retyped
    ``SkelRoot``; a ``Skeleton`` of P root joints (``part_000``…) whose
    bind/rest transforms sit at the part centroids; a ``SkelAnimation`` with
    per-frame translations/rotations/scales; per mesh ``skel:skeleton``,
    top-k ``primvars:skel:jointIndices/jointWeights`` and
    ``primvars:skel:geomBindTransform``, the rest points as the (untimed)
    ``points`` value, no time-sampled points.
``shot_path`` (optional)
    ``subLayers = [points layer, input]``; with ``rig=True`` also
    ``shot_rig_path`` (default ``<shot stem>.rig<ext>``) = ``[rig layer, input]``.

Why two layers and not a variant set: the input is sublayered, so its
opinions are *local*, and local opinions beat variant opinions (LIVRPS).  A
``points`` variant could never override the input's authored rest ``points``,
nor a ``rig`` variant its ``Xform`` type; and the time-sampled points cannot
be local either, because skinning reads ``points(t)`` as its rest (double
deformation).  One layer per output keeps points and skinning from ever
deforming the same mesh; a shot picks one by sublayering it.

The skeleton lives in the target root's space (no transform on the Skeleton
prim, which is how DCCs such as Blender expect it): with K the canonical →
root transform, joint j binds at ``K c_j`` (c_j the part centroid), its
skinning transform is ``K M_j K^-1`` and each ``geomBindTransform`` is
``K · local_to_canonical``.  K is a similarity whenever the root's world
transform is (rotation, uniform scale, translation), so the conjugated part
transforms stay rigid; otherwise the skeleton space falls back to the
canonical frame itself (K carried as the Skeleton prim's transform).  Target
transforms are assumed static (``MeshRange.local_to_canonical`` is applied
at every frame).

Every write is atomic (temporary file in the destination directory, then
``os.replace``) and deterministic: identical inputs give identical bytes, the
only clock-dependent value being ``customLayerData["hmcUsd"]["date"]``, which
honours ``SOURCE_DATE_EPOCH`` (or a ``"date"`` entry in ``provenance``).
"""

from __future__ import annotations

import datetime as _dt
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from ..errors import BadInputError, HmcError, bad_input
from ..geometry.skinning import DEFAULT_TOP_K, influence_matrix, top_k_influences
from ..structures import MeshRange, MethodOutput, TargetCharacter
from .gf import gf_to_np, np_to_gf, np_to_gf_array
from .schema import PART_SKINNING_API
from .stage import stage_label

#: Name of the Skeleton prim created under the target root (rig layer).
SKELETON_NAME = "HmcSkeleton"
#: Name of the SkelAnimation prim, a child of the Skeleton.
ANIMATION_NAME = "HmcAnimation"
#: Key of our entry in the layers' ``customLayerData``.
PROVENANCE_KEY = "hmcUsd"

_EXTENSIONS = (".usda", ".usdc", ".usd")
#: What each written layer is called in messages.
_ROLE = {"result": "result layer", "rig": "rig layer", "shot": "shot layer", "shot_rig": "rig shot layer"}


# --------------------------------------------------------------------------- numpy helpers


def part_centroids(rest_vertices: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Weighted centroid of every part, ``c_j = W_j^T V / |W_j|_1``.

    Parameters
    ----------
    rest_vertices : (V, 3) float
    weights : (V, P) float

    Returns
    -------
    centroids : (P, 3) float64; a part with no weight gets the mesh centroid.
    """
    v = np.asarray(rest_vertices, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    mass = w.sum(axis=0)
    c = (w.T @ v) / np.where(mass > 0.0, mass, 1.0)[:, None]
    c[mass <= 0.0] = v.mean(axis=0)
    return c


def _apply(m: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``m`` (4, 4) column-vector affine applied to points (..., 3)."""
    return p @ m[:3, :3].T + m[:3, 3]


def _timestamp(provenance: dict) -> str:
    if "date" in provenance:
        return str(provenance["date"])
    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    when = (
        _dt.datetime.fromtimestamp(int(epoch), _dt.timezone.utc)
        if epoch
        else _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0)
    )
    return when.strftime("%Y-%m-%dT%H:%M:%SZ")


def _plain(value):
    """Provenance value → something a VtDictionary holds (lists become Vt arrays)."""
    from pxr import Vt

    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value)
    if isinstance(value, str):
        return value
    if isinstance(value, (list, tuple, np.ndarray)):
        items = list(np.asarray(value).ravel()) if isinstance(value, np.ndarray) else list(value)
        if items and all(isinstance(x, (bool, np.bool_)) for x in items):
            return Vt.BoolArray([bool(x) for x in items])
        if items and all(isinstance(x, (int, np.integer)) and not isinstance(x, bool) for x in items):
            return Vt.Int64Array([int(x) for x in items])
        if items and all(isinstance(x, (int, float, np.integer, np.floating)) for x in items):
            return Vt.DoubleArray([float(x) for x in items])
        return Vt.StringArray([str(x) for x in items])
    return str(value)


# --------------------------------------------------------------------------- checks


def _check_inputs(target: TargetCharacter, output: MethodOutput, times: np.ndarray, top_k: int):
    """Shapes and finiteness of everything but streamed points (checked per chunk as skinned)."""
    times = np.asarray(times, dtype=np.float64)
    weights = np.asarray(output.part_weights, dtype=np.float64)
    xforms = np.asarray(output.part_transforms, dtype=np.float64)
    v_count = len(target.rest_vertices)
    if times.ndim != 1 or len(times) == 0:
        raise HmcError(f"times must be (T,) with T >= 1, got {times.shape}")
    checked = [("times", times), ("part_weights", weights), ("part_transforms", xforms)]
    if output.streamed:
        rest = np.asarray(output.rest_vertices)
        if rest.shape != (v_count, 3):
            raise HmcError(f"rest_vertices of a streamed output must be (V, 3) = {(v_count, 3)}, got {rest.shape}")
        checked.append(("rest_vertices", rest))
    else:
        points = np.asarray(output.points)
        if points.shape != (len(times), v_count, 3):
            raise HmcError(f"points must be (T, V, 3) = {(len(times), v_count, 3)}, got {points.shape}")
        checked.append(("points", points))
    if weights.ndim != 2 or weights.shape[0] != v_count or weights.shape[1] == 0:
        raise HmcError(f"part_weights must be (V, P) with V = {v_count}, got {weights.shape}")
    if xforms.shape != (len(times), weights.shape[1], 4, 4):
        raise HmcError(f"part_transforms must be (T, P, 4, 4) = {(len(times), weights.shape[1], 4, 4)}, got {xforms.shape}")
    for name, arr in checked:
        if not np.isfinite(arr).all():
            raise HmcError(f"{name} holds non-finite values")
    if np.any(weights < 0.0) or np.any(weights.sum(axis=1) <= 0.0):
        raise HmcError("part_weights must be non-negative with positive row sums")
    if np.any(np.diff(times) <= 0.0):
        raise HmcError("times must be strictly increasing")
    if int(top_k) < 1:
        raise BadInputError(f"top_k must be >= 1, got {top_k}")
    if not target.meshes:
        raise HmcError(f"{target.prim_path}: target has no meshes to write")
    for m in target.meshes:
        if m.start < 0 or m.count <= 0 or m.start + m.count > v_count:
            raise HmcError(f"{m.prim_path}: vertex range [{m.start}, {m.start + m.count}) outside 0..{v_count}")
    return times, weights, xforms


def _check_out_path(path: str, what: str) -> Path:
    p = Path(path)
    if p.suffix.lower() not in _EXTENSIONS:
        raise bad_input(f"{what} must end in {', '.join(_EXTENSIONS)}", path)
    return p


def _export(layer, tmp: str, dst) -> None:
    """``layer.Export(tmp)`` or one HmcError naming ``dst`` and why (disk full, file size limit)."""
    from pxr import Tf

    from .stage import tf_reasons

    reasons = []
    try:
        ok = layer.Export(tmp)
    except Tf.ErrorException as exc:
        ok, reasons = False, [r for r in tf_reasons(str(exc)) if r]
    if ok:
        return
    raise HmcError(f"{dst}: could not write the layer ({_write_failure(tmp, reasons)})")


def _write_failure(tmp: str, reasons: list) -> str:
    """Why writing ``tmp`` failed, in words: USD often says nothing (an empty ErrorException)."""
    import resource

    size = os.path.getsize(tmp) if os.path.exists(tmp) else 0
    limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    if limit != resource.RLIM_INFINITY and size >= limit * 0.5:
        return f"file too large: the file size limit (ulimit -f) is {limit} bytes"
    try:
        st = os.statvfs(os.path.dirname(os.path.abspath(tmp)))
        if st.f_bavail * st.f_frsize < max(size, 1 << 20):
            return "no space left on the device"
    except OSError:
        pass
    return reasons[0] if reasons else "USD failed to export it"


#: Longest file name most file systems allow (bytes).
_NAME_MAX = 255
#: Marker between a temporary file's parts: ``.<name>~hmc~<pid>~<random><suffix>``.
_TMP_MARK = "~hmc~"


def _temp_prefix(dst: Path) -> str:
    """``.<name>~hmc~`` for the temporaries of ``dst``: the name cut (plus a hash of it) so that a
    temporary's whole name stays within 255 bytes even for a 250-byte destination name."""
    import hashlib

    name = dst.name
    room = _NAME_MAX - len(dst.suffix.encode()) - 1 - len(_TMP_MARK) - 8 - 1 - 10  # pid, "~", random
    if len(name.encode()) > room:
        digest = hashlib.sha1(name.encode()).hexdigest()[:10]
        name = name.encode()[: room - 11].decode("utf-8", "ignore") + "-" + digest
    return f".{name}{_TMP_MARK}"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # somebody else's live process
        return True
    return True


def remove_stale_temporaries(dst) -> list:
    """Delete the temporaries of ``dst`` left by runs that died (kill -9, power loss); returns them.

    A temporary is ``.<name>~hmc~<pid>~<random><suffix>`` next to ``dst``; it is stale
    when process ``pid`` no longer exists (or is this process, from an earlier write).
    """
    dst = Path(dst)
    parent = dst.parent if str(dst.parent) else Path(".")
    prefix = _temp_prefix(dst)
    removed = []
    try:
        entries = os.listdir(parent)
    except OSError:
        return removed
    for entry in entries:
        if not (entry.startswith(prefix) and entry.endswith(dst.suffix)):
            continue
        pid_text = entry[len(prefix):].split("~", 1)[0]
        if not pid_text.isdigit() or (int(pid_text) != os.getpid() and _pid_alive(int(pid_text))):
            continue
        try:
            os.unlink(parent / entry)
            removed.append(str(parent / entry))
        except OSError:
            pass
    return removed


def _writable_dir(parent: Path) -> bool:
    """Writable by ``os.access`` and by its permission bits (root passes ``os.access`` everywhere)."""
    import stat

    return os.access(parent, os.W_OK) and bool(parent.stat().st_mode & (stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))


class _AtomicFiles:
    """Temporary files next to each destination, moved onto them only on success.

    ``overwrite=False`` commits create-exclusively (a hard link, which fails when the
    destination exists): of two runs racing for one new path, one wins and the other
    gets "exists", never a silent replace.  Temporaries are named after the process
    (:func:`remove_stale_temporaries` deletes those of dead runs first) and removed on
    any failure, SIGINT and SIGTERM included.
    """

    def __init__(self, paths, overwrite: bool = True):
        self.paths = [Path(p) for p in paths]
        self.temps: list[str] = []
        self.overwrite = overwrite

    def __enter__(self):
        try:
            for p in self.paths:
                parent = p.parent if str(p.parent) else Path(".")
                if not parent.is_dir():
                    raise bad_input("output directory does not exist", str(parent))
                if not _writable_dir(parent):
                    raise bad_input("output directory is not writable", str(parent))
                if not self.overwrite and (p.exists() or p.is_symlink()):
                    raise bad_input("output exists; pass --overwrite to replace it", str(p))
                remove_stale_temporaries(p)
                try:
                    fd, tmp = tempfile.mkstemp(dir=parent, prefix=f"{_temp_prefix(p)}{os.getpid()}~",
                                               suffix=p.suffix)
                except OSError as exc:
                    raise bad_input(f"output directory is not writable ({exc.strerror})", str(parent)) from None
                os.close(fd)
                self.temps.append(tmp)
        except BaseException:
            self._cleanup()
            raise
        return self

    def commit(self):
        umask = os.umask(0)
        os.umask(umask)
        for tmp in self.temps:
            # mkstemp creates 0600 files; give the result the usual permissions.
            os.chmod(tmp, 0o666 & ~umask)
        if self.overwrite:
            for tmp, dst in zip(self.temps, self.paths):
                os.replace(tmp, dst)
            self.temps = []
            return
        done = []
        try:
            for tmp, dst in zip(self.temps, self.paths):
                _create_exclusive(tmp, dst)
                done.append(dst)
        except BaseException:
            for dst in done:  # ours: created a moment ago by this commit
                try:
                    os.unlink(dst)
                except OSError:
                    pass
            raise
        self._cleanup()

    def _cleanup(self):
        for tmp in self.temps:
            try:
                os.unlink(tmp)
            except OSError:
                pass
        self.temps = []

    def __exit__(self, exc_type, exc, tb):
        self._cleanup()
        return False


def _create_exclusive(tmp: str, dst: Path) -> None:
    """Put ``tmp``'s content at ``dst`` only if ``dst`` does not exist (atomically where links work)."""
    try:
        os.link(tmp, dst)
        return
    except FileExistsError:
        raise bad_input("output exists (written by another run meanwhile); pass --overwrite to replace it",
                        str(dst)) from None
    except OSError:  # no hard links here (some network / FUSE file systems): claim the name, then move
        pass
    try:
        fd = os.open(dst, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        raise bad_input("output exists (written by another run meanwhile); pass --overwrite to replace it",
                        str(dst)) from None
    os.close(fd)
    os.replace(tmp, dst)


# --------------------------------------------------------------------------- stage helpers


def _input_metadata(stage, times: np.ndarray) -> dict:
    """Stage metadata copied into every written layer (read from the input's root layer)."""
    from pxr import UsdGeom

    root = stage.GetRootLayer()
    meta = {
        # Always authored: a sublayer whose timeCodesPerSecond differs from the root's is rescaled.
        "timeCodesPerSecond": float(stage.GetTimeCodesPerSecond()),
        "framesPerSecond": float(stage.GetFramesPerSecond()),
        "upAxis": str(UsdGeom.GetStageUpAxis(stage)),
        "metersPerUnit": float(UsdGeom.GetStageMetersPerUnit(stage)),
    }
    if root.HasStartTimeCode() or root.HasEndTimeCode():
        meta["startTimeCode"] = float(root.startTimeCode)
        meta["endTimeCode"] = float(root.endTimeCode)
    else:
        meta["startTimeCode"] = float(times[0])
        meta["endTimeCode"] = float(times[-1])
    meta["defaultPrim"] = root.defaultPrim or ""
    return meta


def _set_layer_metadata(layer, meta: dict, *, default_prim: bool) -> None:
    layer.timeCodesPerSecond = meta["timeCodesPerSecond"]
    layer.framesPerSecond = meta["framesPerSecond"]
    layer.startTimeCode = meta["startTimeCode"]
    layer.endTimeCode = meta["endTimeCode"]
    layer.pseudoRoot.SetInfo("upAxis", meta["upAxis"])
    layer.pseudoRoot.SetInfo("metersPerUnit", meta["metersPerUnit"])
    if default_prim and meta["defaultPrim"]:
        layer.defaultPrim = meta["defaultPrim"]


def _world_col(stage, path: str, time: float) -> np.ndarray:
    from pxr import Usd, UsdGeom

    prim = stage.GetPrimAtPath(path)
    if not prim or not prim.IsA(UsdGeom.Xformable):
        return np.eye(4)
    return gf_to_np(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode(time)))


def _authored_attrs(prim, names) -> list:
    """(name, type, variability) of those of ``names`` that ``prim`` authors (a value or time samples)."""
    out = []
    for name in names:
        attr = prim.GetAttribute(name) if prim else None
        if attr and (attr.HasAuthoredValue() or attr.GetNumTimeSamples() > 0):
            out.append((name, attr.GetTypeName(), attr.GetVariability()))
    return out


def _stale_normals(stage, mesh_path: str) -> list:
    """(name, type, variability) of authored normals on the input mesh that would no longer match."""
    return _authored_attrs(stage.GetPrimAtPath(mesh_path), ("normals", "primvars:normals"))


#: UsdSkel properties of an input mesh that make UsdSkel deform it (``skel:skeleton`` is
#: inherited, so it is only cleared on the mesh itself).
_SKIN_ATTRS = ("primvars:skel:jointIndices", "primvars:skel:jointWeights", "skel:joints", "skel:blendShapes")
_SKIN_RELS = ("skel:skeleton", "skel:blendShapeTargets")
#: What the rig layer must still clear after authoring its own binding (influences, skeleton,
#: joint order, skinning method): the input's blend shapes would add shape, its dual-quaternion
#: blend weights would mix into our linear blend.
_RIG_STALE_ATTRS = ("skel:blendShapes", "primvars:skel:skinningBlendWeights")
_RIG_STALE_RELS = ("skel:blendShapeTargets",)


def _stale_skinning(stage, mesh: MeshRange, rig: bool) -> tuple:
    """(attributes as (name, type, variability), relationship names) of the input's skinning to clear on ``mesh``.

    Points layer: everything on a ``skel_bound`` mesh (its points are final; skinning them
    again would deform them twice).  Rig layer: what our own binding does not replace.
    """
    prim = stage.GetPrimAtPath(mesh.prim_path)
    if not prim or not (rig or mesh.skel_bound):
        return [], []
    attr_names, rel_names = (_RIG_STALE_ATTRS, _RIG_STALE_RELS) if rig else (_SKIN_ATTRS, _SKIN_RELS)
    attrs = _authored_attrs(prim, attr_names)
    rels = [name for name in rel_names if (rel := prim.GetRelationship(name)) and rel.HasAuthoredTargets()]
    if not rig and "skel:skeleton" not in rels:
        rels.append("skel:skeleton")  # an empty list here also stops the one inherited from the SkelRoot
    return attrs, rels


def _author_unskinned(layer, stage, target, rig: bool) -> None:
    """Block the input's stale skinning (:func:`_stale_skinning`) on every target mesh."""
    from pxr import Sdf

    for m in target.meshes:
        attrs, rels = _stale_skinning(stage, m, rig)
        if not attrs and not rels:
            continue
        spec = Sdf.CreatePrimInLayer(layer, Sdf.Path(m.prim_path))
        for name, vtype, variability in attrs:
            Sdf.AttributeSpec(spec, name, vtype, variability).default = Sdf.ValueBlock()
        for name in rels:
            Sdf.RelationshipSpec(spec, name, False).targetPathList.ClearEditsAndMakeExplicit()


# --------------------------------------------------------------------------- layer authoring


def _author_common(layer, stage, target, indices, kept, normals_by_mesh) -> None:
    """Part-skinning primvars, the schema, normal blocks and un-instancing (both layers)."""
    from pxr import Sdf, Vt

    k = indices.shape[1]
    for root in sorted(set(target.instance_roots)):
        spec = Sdf.CreatePrimInLayer(layer, Sdf.Path(root))
        spec.SetInfo("instanceable", False)
    for m, stale in zip(target.meshes, normals_by_mesh):
        spec = Sdf.CreatePrimInLayer(layer, Sdf.Path(m.prim_path))
        spec.SetInfo("apiSchemas", Sdf.TokenListOp.Create(prependedItems=[PART_SKINNING_API]))
        sl = slice(m.start, m.start + m.count)
        _author_influences(spec, "primvars:hmc:partIndices", "primvars:hmc:partWeights", indices[sl], kept[sl], k)
        for name, vtype, variability in stale:
            Sdf.AttributeSpec(spec, name, vtype, variability).default = Sdf.ValueBlock()


def _points_specs(layer, target) -> list:
    """Create the time-sampled ``points`` / ``extent`` specs of every mesh (samples come later).

    Returns
    -------
    list of (points path, extent path, canonical → mesh-local (4, 4) float64), one per mesh.
    """
    from pxr import Sdf

    out = []
    for m in target.meshes:
        spec = Sdf.CreatePrimInLayer(layer, Sdf.Path(m.prim_path))
        pts_attr = Sdf.AttributeSpec(spec, "points", Sdf.ValueTypeNames.Point3fArray)
        ext_attr = Sdf.AttributeSpec(spec, "extent", Sdf.ValueTypeNames.Float3Array)
        out.append((pts_attr.path, ext_attr.path, np.linalg.inv(np.asarray(m.local_to_canonical, dtype=np.float64))))
    return out


def _author_points(layer, specs, target, times: np.ndarray, points: np.ndarray) -> None:
    """Time samples of mesh-local float32 points and extents for a chunk of frames.

    ``times`` (Tc,) and ``points`` (Tc, V, 3) float64 canonical frame; one frame is
    converted at a time so the float32 copies stay small.  Raises HmcError on
    non-finite points.
    """
    from pxr import Vt

    for (pts_path, ext_path, inv), m in zip(specs, target.meshes):
        sl = slice(m.start, m.start + m.count)
        identity = np.array_equal(inv, np.eye(4))
        for t, frame in zip(times, points):
            q = frame[sl] if identity else _apply(inv, frame[sl])
            with np.errstate(over="ignore"):  # overflow becomes inf, refused just below
                p = np.ascontiguousarray(q, dtype=np.float32)
            ext = _extent(p)
            # min/max propagate NaN and ±inf (also float32 overflow): a free finiteness check.
            if not np.isfinite(ext).all():
                raise HmcError(f"{m.prim_path}: points at time {float(t)} are non-finite")
            layer.SetTimeSample(pts_path, float(t), Vt.Vec3fArray.FromNumpy(p))
            layer.SetTimeSample(ext_path, float(t), Vt.Vec3fArray.FromNumpy(ext))


def _extent(p: np.ndarray) -> np.ndarray:
    """(2, 3) [min, max] of points (N, 3), same dtype.

    ``p.min(axis=0)`` on (N, 3) runs a 3-wide inner loop (~0.5 ms per 20k points);
    reducing (N/16, 48) blocks first is ~7× faster and exact (min/max do not round).
    """
    n = len(p) - len(p) % 16
    lo = p[:n].reshape(-1, 48).min(axis=0).reshape(16, 3).min(axis=0) if n else None
    hi = p[:n].reshape(-1, 48).max(axis=0).reshape(16, 3).max(axis=0) if n else None
    if n < len(p):
        rest_lo, rest_hi = p[n:].min(axis=0), p[n:].max(axis=0)
        lo = rest_lo if lo is None else np.minimum(lo, rest_lo)
        hi = rest_hi if hi is None else np.maximum(hi, rest_hi)
    return np.stack([lo, hi])


#: Skinned values held per chunk of frames when streaming (T_chunk × V × 3 float64 ≈ 64 MB):
#: wide chunks make the sparse LBS product efficient (see MethodOutput.frame_points).
_CHUNK_VALUES = 1 << 23


def _frame_chunks(t_count: int, v_count: int):
    """(start, stop) ranges of frames covering 0..T, each ≲ ``_CHUNK_VALUES`` skinned values."""
    step = max(1, _CHUNK_VALUES // max(1, 3 * v_count))
    return [(s, min(s + step, t_count)) for s in range(0, t_count, step)]


def _rig_layer(layer, stage, target, weights, xforms, times, indices, kept):
    """UsdSkel rig: SkelRoot, Skeleton (+SkelAnimation) in the canonical frame, mesh bindings.

    Returns ``(root extent path, canonical → root (4, 4))``: the root's per-frame
    extent needs the points, which :func:`write_result` authors chunk by chunk.
    """
    from pxr import Sdf, UsdSkel, Vt

    root_path = Sdf.Path(target.prim_path)
    p_count = weights.shape[1]
    k = indices.shape[1]
    rest = np.asarray(target.rest_vertices, dtype=np.float64)

    # K: canonical → root space, (mesh → root) · (canonical → mesh); the same for every mesh.
    m0 = target.meshes[0]
    t0 = float(times[0])
    mesh_to_root = np.linalg.inv(_world_col(stage, target.prim_path, t0)) @ _world_col(stage, m0.prim_path, t0)
    canon_to_root = mesh_to_root @ np.linalg.inv(np.asarray(m0.local_to_canonical, dtype=np.float64))
    if _is_similarity(canon_to_root):
        skel_from_canon, skel_xform = canon_to_root, None
    else:  # conjugating by K would shear the parts: skin in the canonical frame instead
        skel_from_canon, skel_xform = np.eye(4), canon_to_root
    canon_from_skel = np.linalg.inv(skel_from_canon)

    root_spec = Sdf.CreatePrimInLayer(layer, root_path)
    root_spec.typeName = "SkelRoot"
    ext_attr = Sdf.AttributeSpec(root_spec, "extent", Sdf.ValueTypeNames.Float3Array)

    joints = Vt.TokenArray([f"part_{j:03d}" for j in range(p_count)])
    centroids = part_centroids(rest, weights)
    bind = np.tile(np.eye(4), (p_count, 1, 1))
    bind[:, :3, 3] = _apply(skel_from_canon, centroids)

    skel_spec = Sdf.PrimSpec(root_spec, SKELETON_NAME, Sdf.SpecifierDef, "Skeleton")
    skel_path = skel_spec.path
    anim_spec = Sdf.PrimSpec(skel_spec, ANIMATION_NAME, Sdf.SpecifierDef, "SkelAnimation")
    skel_spec.SetInfo("apiSchemas", Sdf.TokenListOp.Create(prependedItems=["SkelBindingAPI"]))
    uniform = Sdf.VariabilityUniform
    Sdf.AttributeSpec(skel_spec, "joints", Sdf.ValueTypeNames.TokenArray, uniform).default = joints
    bind_vt = np_to_gf_array(bind)
    Sdf.AttributeSpec(skel_spec, "bindTransforms", Sdf.ValueTypeNames.Matrix4dArray, uniform).default = bind_vt
    Sdf.AttributeSpec(skel_spec, "restTransforms", Sdf.ValueTypeNames.Matrix4dArray, uniform).default = bind_vt
    rel = Sdf.RelationshipSpec(skel_spec, "skel:animationSource", False)
    rel.targetPathList.explicitItems = [anim_spec.path]
    if skel_xform is not None:
        Sdf.AttributeSpec(skel_spec, "xformOp:transform", Sdf.ValueTypeNames.Matrix4d).default = np_to_gf(skel_xform)
        Sdf.AttributeSpec(skel_spec, "xformOpOrder", Sdf.ValueTypeNames.TokenArray, uniform).default = Vt.TokenArray(
            ["xformOp:transform"]
        )

    # Joints are roots, so local = skeleton space: J_j(t) = K M_j(t) K^-1 · Bind_j, which
    # makes the skinning transform J_j · Bind_j^-1 the part transform in skeleton space.
    Sdf.AttributeSpec(anim_spec, "joints", Sdf.ValueTypeNames.TokenArray, uniform).default = joints
    tr_attr = Sdf.AttributeSpec(anim_spec, "translations", Sdf.ValueTypeNames.Float3Array)
    rot_attr = Sdf.AttributeSpec(anim_spec, "rotations", Sdf.ValueTypeNames.QuatfArray)
    sc_attr = Sdf.AttributeSpec(anim_spec, "scales", Sdf.ValueTypeNames.Half3Array)
    local = skel_from_canon @ xforms @ canon_from_skel @ bind[None]
    for t, frame in zip(times, local):
        decomposed = UsdSkel.DecomposeTransforms(np_to_gf_array(frame))
        if not decomposed:
            raise HmcError(f"part transforms at time {t} cannot be decomposed into translate/rotate/scale")
        translations, rotations, scales = decomposed
        layer.SetTimeSample(tr_attr.path, float(t), translations)
        layer.SetTimeSample(rot_attr.path, float(t), rotations)
        layer.SetTimeSample(sc_attr.path, float(t), scales)

    for m in target.meshes:
        spec = Sdf.CreatePrimInLayer(layer, Sdf.Path(m.prim_path))
        # Prepended after _author_common's list op is replaced: keep both schemas.
        spec.SetInfo("apiSchemas", Sdf.TokenListOp.Create(prependedItems=["SkelBindingAPI", PART_SKINNING_API]))
        sl = slice(m.start, m.start + m.count)
        l2c = np.asarray(m.local_to_canonical, dtype=np.float64)
        rest_local = _apply(np.linalg.inv(l2c), rest[sl]).astype(np.float32)
        # The rest points as the untimed value: skinning reads points(t) as its rest,
        # and this also overrides any time samples the input may carry.
        Sdf.AttributeSpec(spec, "points", Sdf.ValueTypeNames.Point3fArray).default = Vt.Vec3fArray.FromNumpy(rest_local)
        Sdf.AttributeSpec(spec, "extent", Sdf.ValueTypeNames.Float3Array).default = Vt.Vec3fArray.FromNumpy(
            np.stack([rest_local.min(axis=0), rest_local.max(axis=0)])
        )
        srel = Sdf.RelationshipSpec(spec, "skel:skeleton", False)
        srel.targetPathList.explicitItems = [skel_path]
        _author_influences(spec, "primvars:skel:jointIndices", "primvars:skel:jointWeights", indices[sl], kept[sl], k)
        # Always authored: skel:joints and the skinning method are inherited, so an input's
        # mesh-local joint order (on the mesh or any ancestor) would re-map our indices, and a
        # dualQuaternion method would not be the linear blend the points layer shows.
        Sdf.AttributeSpec(spec, "skel:joints", Sdf.ValueTypeNames.TokenArray, uniform).default = joints
        Sdf.AttributeSpec(spec, "primvars:skel:skinningMethod", Sdf.ValueTypeNames.Token, uniform).default = "classicLinear"
        Sdf.AttributeSpec(spec, "primvars:skel:geomBindTransform", Sdf.ValueTypeNames.Matrix4d).default = np_to_gf(
            skel_from_canon @ l2c
        )
    return ext_attr.path, canon_to_root


def _author_root_extents(layer, ext_path, canon_to_root, times, points) -> None:
    """The SkelRoot's per-frame extent (root space) for a chunk (Tc,) times, (Tc, V, 3) points."""
    from pxr import Vt

    for t, p in zip(times, points):
        ext = _extent(_apply(canon_to_root, p)).astype(np.float32)
        layer.SetTimeSample(ext_path, float(t), Vt.Vec3fArray.FromNumpy(ext))


def _is_similarity(m: np.ndarray, tol: float = 1e-9) -> bool:
    """Whether the affine (4, 4) ``m`` is rotation × uniform scale (+ translation)."""
    a = m[:3, :3]
    gram = a.T @ a
    s2 = np.trace(gram) / 3.0
    return bool(s2 > 0.0 and np.abs(gram - s2 * np.eye(3)).max() <= tol * s2 and np.linalg.det(a) > 0.0)


def _shot_layer(layer, shot_path: Path, sublayers: list, meta: dict) -> None:
    # Lexical absolute paths, not resolve(): USD anchors a relative sublayer to the path
    # the shot is opened by, so symlinked directories must not be resolved away.
    paths = []
    base = os.path.dirname(os.path.abspath(shot_path))
    for p in sublayers:
        p = os.path.abspath(p)
        try:
            paths.append(Path(os.path.relpath(p, base)).as_posix())
        except ValueError:  # different drive (Windows)
            paths.append(Path(p).as_posix())
    layer.subLayerPaths = paths
    _set_layer_metadata(layer, meta, default_prim=True)


def _default_sibling(path: Path, tag: str) -> Path:
    return path.with_name(f"{path.stem}.{tag}{path.suffix}")


def _author_influences(spec, indices_name: str, weights_name: str, indices: np.ndarray, weights: np.ndarray,
                       k: int) -> None:
    """Author a top-k influence pair (int indices, float weights; vertex interpolation, elementSize k)."""
    from pxr import Sdf, Vt

    for name, vtype, values in (
        (indices_name, Sdf.ValueTypeNames.IntArray, Vt.IntArray.FromNumpy(np.ascontiguousarray(indices.ravel()))),
        (weights_name, Sdf.ValueTypeNames.FloatArray, Vt.FloatArray.FromNumpy(np.ascontiguousarray(weights.ravel()))),
    ):
        attr = Sdf.AttributeSpec(spec, name, vtype)
        attr.SetInfo("interpolation", "vertex")
        attr.SetInfo("elementSize", k)
        attr.default = values


# --------------------------------------------------------------------------- public API


def check_rig_target(stage, prim_path: str, input_path=None) -> None:
    """Refuse a rig for a target that cannot become a SkelRoot (a Mesh itself, or the pseudo-root)."""
    from pxr import UsdGeom

    prim = stage.GetPrimAtPath(prim_path)
    if not prim or prim.IsA(UsdGeom.Mesh) or prim.IsPseudoRoot():
        raise bad_input("a rig needs a target prim above its meshes (it becomes the SkelRoot)",
                        stage_label(stage, input_path), prim_path)


def write_result(
    out_path,
    stage,
    target: TargetCharacter,
    output: MethodOutput,
    times: np.ndarray,
    *,
    source_prim: str,
    provenance: dict,
    rig: bool = False,
    top_k: int = DEFAULT_TOP_K,
    shot_path=None,
    input_path=None,
    rig_path=None,
    shot_rig_path=None,
    overwrite: bool = True,
) -> dict:
    """Write a retarget result next to (never into) the input stage.

    Parameters
    ----------
    out_path : str or Path
        The points layer (``.usdc`` recommended for point caches, or ``.usda``).
    stage : Usd.Stage
        The input stage the target was read from (metadata, transforms, normals).
    target : TargetCharacter
    output : MethodOutput
        ``points`` (T, V, 3) float64 canonical frame; ``part_weights`` (V, P);
        ``part_transforms`` (T, P, 4, 4) column-vector, canonical frame.  A streamed
        output (``points=None``) is skinned here a chunk of frames at a time
        (:meth:`MethodOutput.frame_points`), so peak memory is the layers' own
        float32 samples plus one chunk, never (T, V, 3) float64.
    times : (T,) float64
        Time codes of the frames (stage time of the input).
    source_prim : str
        Recorded as provenance.
    provenance : dict
        Extra ``customLayerData["hmcUsd"]`` entries (method, checksum, config…).
    rig : bool
        Also write the UsdSkel rig layer.
    top_k : int
        Part influences kept per vertex (primvars and rig); clipped to P.  Default
        :data:`~hmc_usd.geometry.skinning.DEFAULT_TOP_K`.
    shot_path : str or Path, optional
        Also write a shot layer sublayering ``[out_path, input]`` (relative paths).
    input_path : str or Path, optional
        The input file for the shot layer; default the stage's root layer.
    rig_path, shot_rig_path : str or Path, optional
        Override the default ``<stem>.rig<ext>`` names of the rig layer and rig shot.
    overwrite : bool
        Replace existing files (default); False creates each file exclusively and
        raises BadInputError when one exists (also when another run wrote it meanwhile).

    Returns
    -------
    dict with ``result``, ``rig``, ``shot``, ``shot_rig`` (absolute paths or None) and
    the summary ``frames``, ``meshes``, ``vertices``, ``parts``, ``top_k`` (K used),
    ``truncated_weight_max``, with ``rig``, ``rig_max_error`` (max distance, canonical
    units, between the top-k LBS the rig evaluates to and ``output.points``), and
    ``timings``: seconds spent in ``skin`` (LBS of streamed points) and ``export``.

    Raises
    ------
    BadInputError
        Unwritable or invalid output paths, an output that is one of the input's
        layers, a shot without an input file, a rig for a target that is itself a Mesh.
    HmcError
        Malformed ``output`` (shapes, non-finite values).
    """
    from pxr import Sdf, UsdGeom

    from .._version import __version__

    times, weights, xforms = _check_inputs(target, output, times, top_k)
    out = _check_out_path(out_path, "output layer")
    targets = {"result": out}
    if rig:
        check_rig_target(stage, target.prim_path, input_path)
        targets["rig"] = _check_out_path(rig_path or _default_sibling(out, "rig"), "rig layer")
    if shot_path:
        shot = _check_out_path(shot_path, "shot layer")
        targets["shot"] = shot
        if rig:
            targets["shot_rig"] = _check_out_path(shot_rig_path or _default_sibling(shot, "rig"), "rig shot layer")
        input_file = input_path or stage.GetRootLayer().realPath
        if not input_file:
            raise bad_input("a shot layer needs the input stage saved to a file",
                            stage_label(stage, input_path), target.prim_path)
        input_file = Path(input_file)
    resolved = [os.path.realpath(p) for p in targets.values()]
    seen = {}
    for (key, p), r in zip(targets.items(), resolved):
        if r in seen:
            raise bad_input(f"the {_ROLE[key]} is also the {_ROLE[seen[r]]}; output paths must differ", str(p))
        seen[r] = key
    used = {os.path.realpath(lyr.realPath) for lyr in stage.GetUsedLayers() if lyr.realPath}
    if input_path:
        used.add(os.path.realpath(input_path))
    for p, r in zip(targets.values(), resolved):
        if r in used:
            raise bad_input("refusing to overwrite a layer of the input stage", str(p))

    meta = _input_metadata(stage, times)
    k = min(int(top_k), weights.shape[1])
    indices, kept, truncated = top_k_influences(weights, k)
    normals = [_stale_normals(stage, m.prim_path) for m in target.meshes]
    info = {
        "version": __version__,
        "sourcePrim": str(source_prim),
        "targetPrim": str(target.prim_path),
        "frameRange": [float(times[0]), float(times[-1])],
        "frameCount": int(len(times)),
        "topK": int(k),
        "parts": int(weights.shape[1]),
    }
    info.update({str(key): val for key, val in (provenance or {}).items()})
    info["version"] = __version__
    info["date"] = _timestamp(provenance or {})
    info.setdefault("method", "unknown")

    layers = {}
    timings = {"skin": 0.0}
    rig_err = 0.0
    with _AtomicFiles(targets.values(), overwrite=overwrite) as files:
        result_layer = Sdf.Layer.CreateAnonymous(out.suffix)
        rig_layer = Sdf.Layer.CreateAnonymous(targets["rig"].suffix) if rig else None
        with Sdf.ChangeBlock():
            _set_layer_metadata(result_layer, meta, default_prim=False)
            result_layer.customLayerData = {PROVENANCE_KEY: _plain(dict(info, output="points"))}
            _author_common(result_layer, stage, target, indices, kept, normals)
            _author_unskinned(result_layer, stage, target, rig=False)
            specs = _points_specs(result_layer, target)
            if rig:
                _set_layer_metadata(rig_layer, meta, default_prim=False)
                rig_layer.customLayerData = {PROVENANCE_KEY: _plain(dict(info, output="rig"))}
                _author_common(rig_layer, stage, target, indices, kept, normals)
                root_ext, canon_to_root = _rig_layer(rig_layer, stage, target, weights, xforms, times, indices, kept)
                _author_unskinned(rig_layer, stage, target, rig=True)
                # The rig's own LBS (top-k weights), streamed like the points.
                topk = MethodOutput(None, influence_matrix(indices, kept, weights.shape[1]), xforms,
                                    rest_vertices=target.rest_vertices)
            # Stream the points a chunk of frames at a time: only the layers' own
            # float32 samples accumulate (a streamed output is skinned here).
            for start, stop in _frame_chunks(len(times), len(target.rest_vertices)):
                t0 = time.perf_counter()
                pts = output.frame_points(start, stop)
                timings["skin"] += time.perf_counter() - t0
                if pts.shape != (stop - start, len(target.rest_vertices), 3):
                    raise HmcError(f"points of frames {start}..{stop - 1} have shape {pts.shape}")
                _author_points(result_layer, specs, target, times[start:stop], pts)
                if rig:
                    _author_root_extents(rig_layer, root_ext, canon_to_root, times[start:stop], pts)
                    err = np.linalg.norm(topk.frame_points(start, stop) - pts, axis=-1).max()
                    rig_err = max(rig_err, float(err))
        layers["result"] = result_layer
        if rig:
            layers["rig"] = rig_layer
        if shot_path:
            for key, first in (("shot", "result"), ("shot_rig", "rig")):
                if key in targets:
                    lyr = Sdf.Layer.CreateAnonymous(targets[key].suffix)
                    _shot_layer(lyr, targets[key], [targets[first], input_file], meta)
                    layers[key] = lyr
        # Keys of the root layers' default prim: only when the layer has a spec for it.
        for key in ("result", "rig"):
            lyr = layers.get(key)
            if lyr is not None and meta["defaultPrim"] and lyr.GetPrimAtPath("/" + meta["defaultPrim"]):
                lyr.defaultPrim = meta["defaultPrim"]
        t0 = time.perf_counter()
        for (key, lyr), tmp in zip(layers.items(), files.temps):
            _export(lyr, tmp, targets[key])
        files.commit()
        timings["export"] = time.perf_counter() - t0

    # A layer already open in this process at one of these paths would be stale.
    for p in targets.values():
        lyr = Sdf.Layer.Find(str(p.resolve()))
        if lyr is not None:
            lyr.Reload(force=True)

    summary = {
        "result": str(out.resolve()),
        "rig": str(targets["rig"].resolve()) if "rig" in targets else None,
        "shot": str(targets["shot"].resolve()) if "shot" in targets else None,
        "shot_rig": str(targets["shot_rig"].resolve()) if "shot_rig" in targets else None,
        "frames": int(len(times)),
        "meshes": len(target.meshes),
        "vertices": int(len(target.rest_vertices)),
        "parts": int(weights.shape[1]),
        "top_k": int(k),
        "truncated_weight_max": float(truncated.max()),
    }
    if rig:
        summary["rig_max_error"] = float(rig_err)
    summary["timings"] = timings
    return summary

