"""Contact sheet of training samples (meshes drawn by :mod:`hmc_usd.render`)."""

from __future__ import annotations

import numpy as np


#: Colours of the pieces of a training character (piece id modulo the list).
PALETTE = np.array([[0.75, 0.72, 0.68], [0.35, 0.55, 0.85], [0.85, 0.45, 0.35], [0.45, 0.75, 0.45],
                    [0.8, 0.7, 0.3], [0.6, 0.45, 0.75], [0.3, 0.7, 0.7]])


def draw_mesh(ax, vertices, faces, pieces=None, view: str = "front", title: str | None = None) -> None:
    """Shaded orthographic render of a triangle mesh on a matplotlib axis (:func:`hmc_usd.render.draw_mesh`).

    vertices : (V, 3) metres, Y-up; faces : (F, 3); pieces : (V,) int, piece id per vertex (coloured
    differently, a face takes its first vertex's piece); view : "front" (looking along −Z) or "side" (along −X).
    """
    from ..render import draw_mesh as render_mesh

    f = np.asarray(faces, np.int64)
    colors = None if pieces is None else PALETTE[np.asarray(pieces)[f[:, 0]] % len(PALETTE)]
    render_mesh(ax, vertices, f, colors, view=view, title=title)


def contact_sheet(output, split: str = "train", count: int = 8, seed: int = 0, cache_dir=None, dataset=None):
    """Write a PNG: one row per paired sample — source posed, target rest, target ground truth.

    Half of the rows use a stylized target when the split has them.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .dataset import RetargetSamples

    ds = dataset or RetargetSamples(split, kinds=("paired",), seed=seed, cache_dir=cache_dir, skip_missing=True)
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
