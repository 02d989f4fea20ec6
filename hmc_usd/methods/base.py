"""The one interface every retargeting method implements."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Callable

import numpy as np

from ..structures import MethodOutput

def option_flag(value, name: str, method: str) -> bool:
    """A boolean method option that may come typed (``-O NAME=no``, ``--methods hmc:NAME=false``):
    a bool, 0 / 1, or one of true/false/yes/no/1/0 (any case); anything else is bad input."""
    from ..errors import BadInputError

    if isinstance(value, str):
        if value.lower() not in ("1", "true", "yes", "0", "false", "no"):
            raise BadInputError(f"{method}: {name} must be true or false, got {value!r}")
        return value.lower() in ("1", "true", "yes")
    if isinstance(value, (bool, int, np.bool_, np.integer)) and int(value) in (0, 1):
        return bool(value)
    raise BadInputError(f"{method}: {name} must be true or false, got {value!r}")


def option_number(value, name: str, method: str, low: float, integer: bool = False):
    """A numeric method option at least ``low`` (an ``int`` with ``integer``: 3.5 is refused, not cut); bad
    input names the option and what it got."""
    from ..errors import BadInputError

    kind = "an integer" if integer else "a number"
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise BadInputError(f"{method}: {name} must be {kind} >= {low:g}, got {value!r}")
    if integer and float(value) != int(value):
        raise BadInputError(f"{method}: {name} must be {kind} >= {low:g}, got {value!r}")
    if not value >= low:
        raise BadInputError(f"{method}: {name} must be {kind} >= {low:g}, got {value!r}")
    return int(value) if integer else float(value)


#: ``progress(done, total)`` — called by methods as frames complete.
Progress = Callable[[int, int], None]


class Method(ABC):
    """Source rest mesh + source frames + target rest mesh → target frames and part skinning.

    All inputs and outputs are in the canonical frame (Y-up, metres); a
    method normalises to unit height internally and returns results in the
    caller's units.
    """

    #: Name used by ``--method`` and recorded as provenance.
    name: str = ""

    @abstractmethod
    def retarget(
        self,
        source_rest: np.ndarray,
        source_faces: np.ndarray,
        source_frames: np.ndarray,
        target_rest: np.ndarray,
        target_faces: np.ndarray,
        progress: Progress | None = None,
    ) -> MethodOutput:
        """Retarget a motion.

        Parameters
        ----------
        source_rest : (Vs, 3) float64
        source_faces : (Fs, 3) int64
        source_frames : (T, Vs, 3) float64
        target_rest : (Vt, 3) float64
        target_faces : (Ft, 3) int64
        progress : callable(done, total), optional

        Returns
        -------
        MethodOutput with points (T, Vt, 3), part_weights (Vt, P), part_transforms (T, P, 4, 4).
        """

    def retarget_many(self, source_rest, source_faces, source_frames, targets, progress: Progress | None = None) -> list:
        """Retarget one motion onto several targets: one :class:`MethodOutput` per target.

        ``targets`` is a sequence of ``(target_rest (Vt, 3), target_faces (Ft, 3))``.
        Each output is the one :meth:`retarget` returns for that target alone; methods
        that can share the source's work between targets (hmc: its encoding and pose
        codes) override this.  ``progress(done, total)`` counts frames of all targets.
        """
        targets = list(targets)
        t_count = len(source_frames)
        outs = []
        for i, (rest, faces) in enumerate(targets):
            step = None
            if progress:
                def step(done, total, _i=i):
                    progress(_i * t_count + done, len(targets) * t_count)
            outs.append(self.retarget(source_rest, source_faces, source_frames, rest, faces, progress=step))
        return outs

    def describe(self) -> dict:
        """Provenance for ``customLayerData`` (name plus method-specific keys)."""
        return {"method": self.name}
