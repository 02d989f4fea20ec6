"""The ``real`` test set: glTF characters converted to UsdSkel (``../shared/data/real``).

Layout expected under ``DATA/real``: ``<Name>.usda`` (SkelRoot ``/World/<Name>``,
animated) and ``<Name>_target.usda`` (the same meshes, unrigged, bind pose, at
``/World/<Name>_Target``, same mesh names and vertex order).

Tasks (every stage is composed in memory from those files, like the shot
stages in ``DATA/stages``):

* ``rec.`` on every character S: S → ``S_Target``; GT = S's frames skinned by UsdSkel.
* ``cyc.`` on every character S: S → ``T_Target`` → ``S_Target`` with T = :data:`CYCLE_PARTNER`;
  GT = S's frames.
* ``ret.`` for the pairs in :data:`RET_PAIRS` (CesiumMan ↔ RiggedFigure):
  GT = T's own skeleton posed by world-space rotation transfer from S
  (:func:`hmc_usd.eval.skel_gt.world_rotation_transfer`, joints matched by
  order — the two hierarchies are identical, the names differ) and skinned
  with T's own weights; good to ~2 % of height (the data README).  Root
  travel is scaled by the hip-height ratio, as in the training data and the
  ``human``/``stylized`` sets (BENCHMARKS.md has the figures under the older
  total-height scaling too, as ``real-height``).
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

from .tasks import Task, compose_stage, reorder_to_target

#: Characters used when present.
CHARACTERS = ("CesiumMan", "RiggedFigure", "RiggedSimple")
#: S → T pairs with a rotation-transfer ground truth.
RET_PAIRS = (("CesiumMan", "RiggedFigure"), ("RiggedFigure", "CesiumMan"))
#: The intermediate character T of each S's cycle S → T → S.
CYCLE_PARTNER = {"CesiumMan": "RiggedFigure", "RiggedFigure": "CesiumMan", "RiggedSimple": "CesiumMan"}


def _files(real: Path, name: str):
    return real / f"{name}.usda", real / f"{name}_target.usda"


def available_characters(real) -> list:
    """Characters of :data:`CHARACTERS` with both files present under ``real``."""
    real = Path(real)
    return [n for n in CHARACTERS if all(p.is_file() for p in _files(real, n))]


@lru_cache(maxsize=16)
def _skinned(path: str, prim: str, times: tuple):
    from ..usd.read_skel import read_skinned
    from ..usd.stage import open_stage

    stage = open_stage(path)
    return read_skinned(stage, prim, np.array(times) if times else None)


def _reorder(points, char, target):
    """``points`` (T, V, 3) of ``char``'s merged meshes in ``target``'s vertex order."""
    return reorder_to_target(points, [m.prim_path for m in char.meshes], [(m.start, m.count) for m in char.meshes],
                             target)


def _self_gt(real: Path, name: str):
    """GT for rec./cyc.: S's own frames from UsdSkel, in the S_Target's vertex order."""

    def gt(times, target):
        char = _skinned(str(_files(real, name)[0]), f"/World/{name}", tuple(float(t) for t in times))
        return _reorder(char.frames, char, target)

    return gt


def _transfer_gt(real: Path, src: str, tgt: str, root_scale="hip"):
    """GT for ret.: T's skeleton posed by world-rotation transfer of S's motion, T's skin."""
    from .skel_gt import skin, world_rotation_transfer

    def gt(times, target):
        key = tuple(float(t) for t in times)
        s = _skinned(str(_files(real, src)[0]), f"/World/{src}", key)
        t = _skinned(str(_files(real, tgt)[0]), f"/World/{tgt}", key[:1])
        posed = skin(t, world_rotation_transfer(s, t, root_scale=root_scale))
        return _reorder(posed, t, target)

    return gt


def real_tasks(data_root, kinds=("ret", "rec", "cyc"), frames=None, root_scale="hip", set_name="real") -> list:
    """The ``real`` set's tasks for the characters present under ``data_root/real``.

    Parameters
    ----------
    data_root : str or Path
        The shared data folder (holding ``real/``).
    kinds : iterable of str
        Which of ``ret``, ``rec``, ``cyc`` to build.
    frames : optional ``--frames`` selection applied to every task.
    root_scale : the ret. ground truth's root-travel scale (see
        :func:`~hmc_usd.eval.skel_gt.world_rotation_transfer`).
    set_name : the tasks' set label.

    Returns
    -------
    list[Task] (empty when the folder or characters are absent).
    """
    real = Path(data_root) / "real"
    names = available_characters(real) if real.is_dir() else []
    tasks = []
    for s in names:
        src_file, s_target = _files(real, s)
        if "rec" in kinds:
            tasks.append(Task(
                set=set_name, kind="rec", name=f"{s}→{s}",
                stage=lambda a=s_target, b=src_file: compose_stage([a, b]),
                source=f"/World/{s}", target=f"/World/{s}_Target",
                ground_truth=_self_gt(real, s), frames=frames,
            ))
        partner = CYCLE_PARTNER.get(s)
        if "cyc" in kinds and partner in names:
            t_target = _files(real, partner)[1]
            tasks.append(Task(
                set=set_name, kind="cyc", name=f"{s}→{partner}→{s}",
                stage=lambda a=s_target, b=t_target, c=src_file: compose_stage([a, b, c]),
                source=f"/World/{s}", via=f"/World/{partner}_Target", target=f"/World/{s}_Target",
                ground_truth=_self_gt(real, s), frames=frames,
            ))
    if "ret" in kinds:
        for s, t in RET_PAIRS:
            if s in names and t in names:
                tasks.append(Task(
                    set=set_name, kind="ret", name=f"{s}→{t}",
                    stage=lambda a=_files(real, t)[1], b=_files(real, s)[0]: compose_stage([a, b]),
                    source=f"/World/{s}", target=f"/World/{t}_Target",
                    ground_truth=_transfer_gt(real, s, t, root_scale), frames=frames,
                ))
    order = {"ret": 0, "rec": 1, "cyc": 2}
    return sorted(tasks, key=lambda k: order[k.kind])
