"""Plain numpy data passed between the stages of the flow ``usd → geometry → model → usd``.

Nothing here imports pxr or torch.  All positions are in the *canonical
frame*: world space of the stage, converted to Y-up and metres
(``metersPerUnit`` and ``upAxis`` already applied by the reader).  Methods
normalise to unit height themselves (:mod:`hmc_usd.geometry.normalize`).

Transforms are 4×4 float64 in the column-vector convention,
``p' = M[:3, :3] @ p + M[:3, 3]`` (USD's Gf matrices are row-vector: the
USD layer converts at its boundary).

Dimension names: V vertices, F triangles, T frames (time samples),
J skeleton joints, P parts (the model's handles), K influences kept per
vertex when writing.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class MeshRange:
    """Where one USD Mesh prim lives inside a merged character.

    Attributes
    ----------
    prim_path : str
        Path of the Mesh prim on the composed stage.
    start, count : int
        The mesh's vertices are ``vertices[start:start + count]`` of the merged mesh.
    face_start, face_count : int
        Its triangles are ``faces[face_start:face_start + face_count]``.
    local_to_canonical : (4, 4) float64
        Maps the mesh's authored (local) points to the canonical frame at the
        rest time; the writer applies its inverse to put results back.
    skel_bound : bool
        Target meshes only: the input skins this mesh with UsdSkel (joint
        influences or blend shapes).  Its rest vertices are then the bind pose
        and ``local_to_canonical`` is the mesh's own transform, the one that
        holds once the writer switches that skinning off.
    """

    prim_path: str
    start: int
    count: int
    face_start: int = 0
    face_count: int = 0
    local_to_canonical: np.ndarray = field(default_factory=lambda: np.eye(4))
    skel_bound: bool = False


@dataclass(frozen=True)
class Skeleton:
    """Optional side information about a skinned source.

    Attributes
    ----------
    joint_names : list[str]
        Full joint paths as authored (``"Hips/Spine"``), length J.
    parents : (J,) int64
        Parent index per joint, -1 for roots.
    bind_world : (J, 4, 4) float64
        Joint bind transforms in the canonical frame.
    world : (T, J, 4, 4) float64 or None
        Animated joint transforms in the canonical frame per frame.
    """

    joint_names: list
    parents: np.ndarray
    bind_world: np.ndarray
    world: np.ndarray | None = None


@dataclass(frozen=True)
class SourceAnimation:
    """A skinned or point-cached source character read from a stage.

    Attributes
    ----------
    prim_path : str
        The SkelRoot (or point-cache Mesh / Xform) it was read from.
    rest_vertices : (V, 3) float64
        Bind-pose (rest) vertices, canonical frame, metres.
    faces : (F, 3) int64
        Triangles (n-gons fan-triangulated, winding made right-handed).
    times : (T,) float64
        USD time codes of the frames.
    frames : (T, V, 3) float64
        Posed vertices per frame, canonical frame, metres.
    meshes : list[MeshRange]
        Per-mesh vertex/face ranges inside the merged character.
    skeleton : Skeleton or None
    time_codes_per_second : float
    rest : str
        Where ``rest_vertices`` came from: ``"bind pose"`` (skinned), ``"authored default
        points"`` or ``"first frame (time code t)"`` (point caches; see
        :func:`hmc_usd.usd.read_source.point_cache_rest`).
    """

    prim_path: str
    rest_vertices: np.ndarray
    faces: np.ndarray
    times: np.ndarray
    frames: np.ndarray
    meshes: list
    skeleton: Skeleton | None = None
    time_codes_per_second: float = 24.0
    rest: str = "bind pose"


@dataclass(frozen=True)
class AuthoredAttribute:
    """An attribute the input authors on a prim (a value or time samples), as the writer blocks it.

    Attributes
    ----------
    name : str
        Property name (``"normals"``, ``"primvars:skel:jointIndices"``).
    type_name : str
        Its Sdf value type name as authored (``"normal3f[]"``, ``"int[]"``).
    uniform : bool
        Declared ``uniform`` (else varying).
    """

    name: str
    type_name: str
    uniform: bool = False


@dataclass(frozen=True)
class MeshWriteContext:
    """What the input authors on one target Mesh that the written layers must switch off.

    Attributes
    ----------
    stale_normals : tuple[AuthoredAttribute, ...]
        Authored ``normals`` / ``primvars:normals``: they would not match the new points,
        so both layers block them.
    skinning_attributes, skinning_relationships : tuple[AuthoredAttribute, ...], tuple[str, ...]
        The input's UsdSkel skinning the *points* layer clears (``skel_bound`` meshes only;
        ``skel:skeleton`` is always among the relationships then, to stop an inherited one).
    rig_stale_attributes, rig_stale_relationships : tuple[AuthoredAttribute, ...], tuple[str, ...]
        What the *rig* layer still clears after authoring its own binding (blend shapes,
        dual-quaternion blend weights).
    """

    stale_normals: tuple = ()
    skinning_attributes: tuple = ()
    skinning_relationships: tuple = ()
    rig_stale_attributes: tuple = ()
    rig_stale_relationships: tuple = ()


@dataclass(frozen=True)
class WriteContext:
    """What the USD writer needs from the input stage, captured by the reader at the rest time.

    The writer then never queries the live stage about the target (the stage could
    have changed, and the reader's rest time is the one the rest vertices were read at).

    Attributes
    ----------
    rest_time : float or None
        The time code it was read at (:func:`hmc_usd.usd.stage.rest_time`; None: the
        default time).
    canonical_to_root : (4, 4) float64
        Canonical frame → the target prim's local space at the rest time, column-vector:
        the rig layer's skeleton space (``K`` in :mod:`hmc_usd.usd.rig_layer`).  None when
        that transform is singular.
    can_hold_rig : bool
        Whether the target prim can become a SkelRoot (it is neither a Mesh nor the
        pseudo-root).
    meshes : tuple[MeshWriteContext, ...]
        One per ``TargetCharacter.meshes``, in that order.
    """

    rest_time: float | None
    canonical_to_root: np.ndarray | None
    can_hold_rig: bool
    meshes: tuple = ()


@dataclass(frozen=True)
class TargetCharacter:
    """The unrigged target: every Mesh under the target prim merged.

    Attributes
    ----------
    prim_path : str
        The ``--target`` prim.
    rest_vertices : (V, 3) float64
        Rest vertices, canonical frame, metres.
    faces : (F, 3) int64
        Triangles (fan-triangulated, right-handed).
    meshes : list[MeshRange]
        Per-mesh ranges and local→canonical transforms for writing back.
    instance_roots : list[str]
        Instanceable prims above target meshes (the writer un-instances them).
    write_context : WriteContext or None
        What the writer needs from the input stage, captured by
        :func:`hmc_usd.usd.read_target.read_target`; None for a hand-made target (the
        writer then captures it itself, with the same function, at the rest time).
    """

    prim_path: str
    rest_vertices: np.ndarray
    faces: np.ndarray
    meshes: list
    instance_roots: list = field(default_factory=list)
    write_context: WriteContext | None = None


class MethodOutput:
    """What every retargeting method returns (canonical frame, metres).

    A method whose output is exactly an LBS rig may leave ``points`` out
    (``points=None``) and give ``rest_vertices`` instead: the points are then
    ``lbs(rest_vertices, part_weights, part_transforms)``, computed a chunk
    of frames at a time by :meth:`frame_points` (what the USD writer does, so
    a long shot on a dense target never holds all T × V × 3 values at once).

    Attributes
    ----------
    points : (T, V, 3) float64
        Target vertices per frame.  For methods with a rig this equals
        ``lbs(target_rest, part_weights, part_transforms)`` up to float error.
        For a streamed output (see :attr:`streamed`) reading this attribute
        **materialises** the whole array (8·T·V·3 bytes) and keeps it.
    part_weights : (V, P) float32
        Per-vertex part skinning, rows sum to 1.
    part_transforms : (T, P, 4, 4) float64
        Rest → posed rigid transform of each part per frame.
    info : dict
        Free-form method details recorded as provenance (checksum, config).
        ``info["timings"]`` (seconds per step, e.g. ``setup``, ``frames``), when
        present, is reported by the pipeline and not recorded as provenance.
    rest_vertices : (V, 3) float64 or None
        Full-resolution target rest vertices the rig skins; required when
        ``points`` is None.
    detail : callable or None
        With a streamed output: ``detail(start, stop)`` → (stop − start, V, 3)
        float64 offsets added to the rig's points of those frames (per-vertex
        motion no LBS rig can hold, e.g. :class:`hmc_usd.geometry.detail.DetailTransfer`).
        The points are then the rig plus this; the rig alone is ``part_weights`` /
        ``part_transforms``.
    """

    __slots__ = ("_points", "part_weights", "part_transforms", "info", "rest_vertices", "_skinning", "detail")

    def __init__(self, points=None, part_weights=None, part_transforms=None, info=None, *, rest_vertices=None,
                 detail=None):
        if part_weights is None or part_transforms is None:
            raise ValueError("MethodOutput needs part_weights and part_transforms")
        if points is None and rest_vertices is None:
            raise ValueError("MethodOutput needs points, or rest_vertices to skin them from the rig")
        self._points = points
        self.part_weights = part_weights
        self.part_transforms = part_transforms
        self.info = {} if info is None else info
        self.rest_vertices = None if rest_vertices is None else np.asarray(rest_vertices, dtype=np.float64)
        self._skinning = None
        if detail is not None and points is not None:
            raise ValueError("MethodOutput: detail offsets apply to a streamed output (points=None)")
        self.detail = detail

    def __repr__(self) -> str:
        return (f"MethodOutput(frames={self.frame_count}, vertices={self.vertex_count}, "
                f"parts={np.shape(self.part_weights)[-1]}, streamed={self.streamed})")

    @property
    def streamed(self) -> bool:
        """True while the points are not held in memory (computed from the rig on demand)."""
        return self._points is None

    @property
    def frame_count(self) -> int:
        return int(len(self._points) if self._points is not None else len(self.part_transforms))

    @property
    def vertex_count(self) -> int:
        return int(np.shape(self._points)[1] if self._points is not None else len(self.rest_vertices))

    @property
    def points(self) -> np.ndarray:
        if self._points is None:
            self._points = self.frame_points(0, self.frame_count)
        return self._points

    def _skinner(self):
        """The rig's :class:`~hmc_usd.geometry.skinning.Skinning` (built once, reused for every chunk)."""
        if self._skinning is None:
            from .geometry.skinning import Skinning

            # A sparse part_weights is accepted too (the writer skins its top-k weights this way).
            self._skinning = Skinning(self.rest_vertices, self.part_weights)
        return self._skinning

    def frame_points(self, start: int, stop: int) -> np.ndarray:
        """Points of frames ``start:stop``: (stop − start, V, 3) float64, canonical frame.

        A slice of ``points`` when they are held, else the LBS of the rig for
        just those frames (the full array is never built), plus ``detail`` when
        given; the LBS equals :func:`hmc_usd.geometry.skinning.lbs` up to float
        rounding (~1e-15 relative).
        """
        if self._points is not None:
            return np.asarray(self._points[start:stop], dtype=np.float64)
        pts = self._skinner()(self.part_transforms[start:stop])
        if self.detail is not None:
            pts += self.detail(start, stop)
        return pts
