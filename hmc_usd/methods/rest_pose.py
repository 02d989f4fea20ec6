"""The do-nothing baseline: the target stays in its rest pose every frame."""

from __future__ import annotations

import numpy as np

from ..structures import MethodOutput
from .base import Method


class RestPose(Method):
    """Every frame equals the target rest mesh (one part, identity transforms)."""

    name = "rest-pose"

    def retarget(self, source_rest, source_faces, source_frames, target_rest, target_faces, progress=None):
        t_count = len(source_frames)
        v = np.asarray(target_rest, dtype=np.float64)
        if progress:
            progress(t_count, t_count)
        return MethodOutput(
            points=np.broadcast_to(v, (t_count,) + v.shape).copy(),
            part_weights=np.ones((len(v), 1), dtype=np.float32),
            part_transforms=np.broadcast_to(np.eye(4), (t_count, 1, 4, 4)).copy(),
            info={"method": self.name},
        )
