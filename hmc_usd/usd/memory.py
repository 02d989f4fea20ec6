"""The memory policy of a read: refuse a frames x vertices job that cannot fit, before allocating it."""

from __future__ import annotations

from ..errors import bad_input

__all__ = ["BYTES_PER_FRAME_VERTEX", "available_memory", "check_memory", "check_sizes"]


#: Bytes per (frame, vertex) a retarget holds at its peak, per side: the source's
#: frames (float64 xyz), their normalised copy and the model's float32 input; the
#: target's float32 layer samples and their float64 chunk while exported.
BYTES_PER_FRAME_VERTEX = {"source": 3 * (8 + 8 + 4 + 4), "target": 3 * (4 + 8)}


def available_memory() -> int | None:
    """Bytes the process may still allocate: ``MemAvailable`` (Linux), else None (unknown)."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def check_memory(n_frames: int, n_vertices: int, label, prim_path, what="source") -> None:
    """Refuse a frames × vertices job that cannot fit in memory, before allocating it.

    ``what`` is ``"source"`` or ``"target"`` (:data:`BYTES_PER_FRAME_VERTEX`).
    Raises BadInputError naming the sizes and how to choose fewer frames.
    """
    need = int(n_frames) * int(n_vertices) * BYTES_PER_FRAME_VERTEX[what]
    have = available_memory()
    if have is not None and need > have:
        raise bad_input(
            f"{n_frames} frames x {n_vertices} {what} vertices need about {need / 2**30:.1f} GiB, "
            f"only {have / 2**30:.1f} GiB is available; choose fewer frames with --frames A:BxSTEP",
            label, prim_path)


def check_sizes(n_frames, n_points, label, path, target_size) -> None:
    """check_memory for the source and, when known (``(prim path, vertex count)``), the target."""
    check_memory(n_frames, n_points, label, path)
    if target_size is not None:
        check_memory(n_frames, int(target_size[1]), label, str(target_size[0]), "target")
