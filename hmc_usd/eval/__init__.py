"""Evaluation: PMD metrics, test tasks, tables and figures (numpy; reads stages through hmc_usd.usd).

* :mod:`.metrics` — :func:`pmd`, :func:`jitter`, :func:`jitter_ratio` (numpy only).
* :mod:`.tasks` — :class:`~.tasks.Task` (ret./rec./cyc. through :func:`hmc_usd.api.retarget`).
* :mod:`.real` — the ``real`` set on ``../shared/data/real``; :mod:`.skel_gt` builds its ground truth
  from rigs read by :func:`hmc_usd.usd.read_skel.read_skinned`.
* :mod:`.cases` — the on-disk test-case format (``cases.json``) for the ``human``/``stylized`` sets.
* :mod:`.suite` — methods × sets, tables, JSON, the ``## Quality`` section of BENCHMARKS.md.
* :mod:`.figure` — the error-coloured PNG.

``hmc-usd eval`` (:mod:`hmc_usd.cli.eval`) drives them.
"""

from .metrics import jitter, jitter_ratio, mesh_height, pmd, vertex_errors

__all__ = ["pmd", "jitter", "jitter_ratio", "mesh_height", "vertex_errors"]
