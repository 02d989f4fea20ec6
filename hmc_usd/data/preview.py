"""Contact sheet of training samples (matplotlib, painter's-algorithm mesh rendering)."""

from __future__ import annotations

import numpy as np


def draw_mesh(ax, vertices, faces, pieces=None, view: str = "front", title: str | None = None) -> None:
    """Shaded orthographic render of a triangle mesh on a matplotlib axis.

    vertices : (V, 3) Y-up; faces : (F, 3); pieces : (V,) int, piece id per vertex (coloured
    differently); view : "front" (looking along −Z) or "side" (along −X).
    """
    from matplotlib.collections import PolyCollection

    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if view == "side":
        v = v[:, [2, 1, 0]] * np.array([-1.0, 1.0, 1.0])
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    light = np.array([0.3, 0.5, 0.8])
    light /= np.linalg.norm(light)
    shade = 0.25 + 0.75 * np.clip(np.abs(n @ light), 0, 1)
    order = np.argsort(tri[:, :, 2].mean(1))  # far to near
    palette = np.array([[0.75, 0.72, 0.68], [0.35, 0.55, 0.85], [0.85, 0.45, 0.35], [0.45, 0.75, 0.45],
                        [0.8, 0.7, 0.3], [0.6, 0.45, 0.75], [0.3, 0.7, 0.7]])
    if pieces is not None:
        pc = np.asarray(pieces)[f[:, 0]] % len(palette)
        base = palette[pc]
    else:
        base = np.tile(palette[0], (len(f), 1))
    colors = np.clip(base * shade[:, None], 0, 1)
    ax.add_collection(PolyCollection(tri[order][:, :, :2], facecolors=colors[order], edgecolors="none"))
    lo, hi = v.min(0), v.max(0)
    c, r = (lo + hi) / 2, max(hi[0] - lo[0], hi[1] - lo[1]) / 2 * 1.05
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_aspect("equal")
    ax.axis("off")
    if title:
        ax.set_title(title, fontsize=7)


def contact_sheet(output, dataset, count: int = 8, seed: int = 0):
    """Write a PNG: one row per paired sample — source posed, target rest, target ground truth.

    ``dataset`` is a paired sample stream (:class:`hmc_usd.training.dataset.RetargetSamples`).
    Half of the rows use a stylized target when the split has them.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ds = dataset
    rng = np.random.default_rng([seed, 5])
    samples = []
    stylized = [n for n in ds.names if n.startswith("stylized")]
    while len(samples) < count:
        s = ds.sample(rng)
        want_stylized = len(samples) % 2 == 1 and stylized
        if want_stylized and not s["target"].startswith("stylized"):
            continue
        samples.append(s)
    cols = 3
    fig, axes = plt.subplots(count, cols, figsize=(cols * 2.2, count * 2.3), dpi=110)
    axes = np.atleast_2d(axes)
    for r, s in enumerate(samples):
        src, tgt = ds.bank[s["source"]], ds.bank[s["target"]]
        clip = s["pose"]["clip"]
        clip = clip if isinstance(clip, str) else f"{clip[0]}@{s['pose']['frames'][0]}"
        mir = " (mirrored)" if s["pose"]["mirrored"] else ""
        draw_mesh(axes[r, 0], s["source_posed"][0].numpy(), s["source_faces"].numpy(), src.piece,
                  title=f"{s['source']} · {clip}{mir}")
        draw_mesh(axes[r, 1], s["target_rest"].numpy(), s["target_faces"].numpy(), tgt.piece,
                  title=f"{s['target']} rest ({'+'.join(tgt.piece_names)})")
        draw_mesh(axes[r, 2], s["target_posed"][0].numpy(), s["target_faces"].numpy(), tgt.piece,
                  title="target ground truth")
    fig.tight_layout()
    fig.savefig(output)
    plt.close(fig)
    return output
