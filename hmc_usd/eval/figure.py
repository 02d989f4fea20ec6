"""PNG figure: a few frames, ground truth vs each method, vertices coloured by error."""

from __future__ import annotations

import textwrap

from pathlib import Path

import numpy as np


def pick_task(records, prefer=("ret", "cyc", "rec")):
    """``(set, kind, name)`` of the task to draw: the ret. task (else cyc., rec.) whose ground
    truth moves most from the rest mesh, relative to height."""

    def motion(r):
        return float(np.linalg.norm(r["_gt"] - r["_rest"][None], axis=-1).mean() / r["height"])

    for kind in prefer:
        cands = [r for r in records if r["kind"] == kind and "_gt" in r]
        if cands:
            best = max(cands, key=motion)
            return best["set"], best["kind"], best["name"]
    return None


def colour_limit(errs: dict, outlier: float = 4.0) -> float:
    """Top of the colour scale: the 99th percentile of the errors of every method whose mean error is
    within ``outlier`` × the median method's.

    errs : {method: (T, V) errors / height}.  A baseline far off (the rest pose) would otherwise set
    the scale and paint every learned method the same colour; its panels saturate instead.
    """
    means = {m: float(np.mean(e)) for m, e in errs.items()}
    med = float(np.median(list(means.values())))
    kept = [e.ravel() for m, e in errs.items() if means[m] <= outlier * med] or [e.ravel() for e in errs.values()]
    return max(float(np.percentile(np.concatenate(kept), 99)), 1e-6)


def short_label(method: str) -> str:
    """``hmc:checkpoint=runs/NAME/best.pt`` → ``hmc:NAME`` (panel titles)."""
    return method.replace("checkpoint=runs/", "").replace("/best.pt", "")


def error_figure(records, path, task=None, n_frames: int = 3, methods=None, max_points: int = 4000) -> Path:
    """Draw ground truth and each method's prediction for one task at a few frames.

    Parameters
    ----------
    records : list[dict]
        From :func:`hmc_usd.eval.suite.run_suite` with ``keep_arrays=True``.
    path : str or Path
        PNG to write.
    task : (set, kind, name), optional
        Default :func:`pick_task`.
    n_frames : int
        Evenly spaced frames (rows).
    methods : list[str], optional
        Column order (default: as in the records).
    max_points : int
        Vertices drawn per panel (a fixed random subset for big meshes).

    Returns
    -------
    Path of the PNG.  Front view (X right, Y up); colour = ‖pred − GT‖ / height,
    one scale for the whole figure; the GT column is grey.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    task = task or pick_task(records)
    if task is None:
        raise ValueError("no records with arrays to draw (run the suite with keep_arrays=True)")
    rows = [r for r in records if (r["set"], r["kind"], r["name"]) == tuple(task) and "_gt" in r]
    if methods:
        rows = sorted([r for r in rows if r["method"] in methods], key=lambda r: list(methods).index(r["method"]))
    if not rows:
        raise ValueError(f"no records for task {task}")
    gt = rows[0]["_gt"]
    h = rows[0]["height"]
    t_count, v_count = gt.shape[:2]
    frames = np.unique(np.linspace(0, t_count - 1, max(1, n_frames)).round().astype(int))
    rng = np.random.default_rng(0)
    sub = np.sort(rng.choice(v_count, max_points, replace=False)) if v_count > max_points else np.arange(v_count)
    errs = {r["method"]: np.linalg.norm(r["_pred"] - gt, axis=-1) / h for r in rows}
    vmax = colour_limit({m: e[frames] for m, e in errs.items()})

    # One extent for every panel of a row, so motion and scale are comparable.
    ncols = 1 + len(rows)
    fig, axes = plt.subplots(len(frames), ncols, figsize=(2.2 * ncols + 1.0, 2.9 * len(frames)), squeeze=False,
                             layout="constrained")
    size = float(np.clip(3000.0 / len(sub), 1.0, 8.0))  # small meshes get bigger dots
    sc = None
    for i, f in enumerate(frames):
        pts = [gt[f]] + [r["_pred"][f] for r in rows]
        allp = np.concatenate(pts)
        lo, hi = allp.min(axis=0), allp.max(axis=0)
        pad = 0.05 * (hi[1] - lo[1] + 1e-9)
        for j, p in enumerate(pts):
            ax = axes[i, j]
            order = np.argsort(p[sub, 2])  # draw back to front (larger Z is nearer the viewer)
            idx = sub[order]
            if j == 0:
                ax.scatter(p[idx, 0], p[idx, 1], s=size, c="0.45", linewidths=0)
                title = "ground truth"
            else:
                r = rows[j - 1]
                sc = ax.scatter(p[idx, 0], p[idx, 1], s=size, c=errs[r["method"]][f, idx], cmap="inferno_r",
                                vmin=0.0, vmax=vmax, linewidths=0)
                short = short_label(r["method"])
                label = "\n".join(textwrap.wrap(short, 24, break_on_hyphens=False)) or short
                title = f"{label}\nPMD {100 * errs[r['method']][f].mean():.2f}e-2"
            ax.set_xlim(lo[0] - pad, hi[0] + pad)
            ax.set_ylim(lo[1] - pad, hi[1] + pad)
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(title, fontsize=8)
            if j == 0:
                ax.set_ylabel(f"frame {f}", fontsize=8)
    set_name, kind, name = task
    fig.suptitle(f"{set_name} {kind}. {name}: error / height (front view)", fontsize=9)
    if sc is not None:
        cb = fig.colorbar(sc, ax=axes, shrink=0.6, extend="max")
        cb.set_label("‖pred − GT‖ / height", fontsize=8)
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
