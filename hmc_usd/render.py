"""Flat-shaded orthographic pictures of triangle meshes: panels, contact sheets, GIFs.

Every picture of a mesh in hmc-usd goes through this module (``hmc-usd preview``,
``hmc-usd data preview``, the BENCHMARKS.md figures).  CPU only: a numpy
z-buffer rasteriser (two-sided, one flat colour per face, 2× supersampled),
laid out with matplotlib and written with Pillow.

A numpy rasteriser rather than matplotlib's ``PolyCollection``: building and
drawing a collection costs about a second per 40k-triangle panel, a contact
sheet has dozens of panels, and most triangles of a 20k-vertex body cover
less than a pixel anyway.  The z-buffer is also right where a painter's sort is
not (intersecting limbs).

Conventions
-----------
* Vertices are ``(V, 3)`` (one frame) or ``(T, V, 3)`` float, **metres, Y-up**
  (the canonical frame of :mod:`hmc_usd.structures`); faces ``(F, 3)`` int.
* Views are orthographic cameras looking at the origin's side of the mesh:
  ``"front"`` looks along −Z (screen right = +X), ``"side"`` along −X
  (screen right = −Z), ``"top"`` along −Y (screen right = +X, screen up = −Z).
  Screen up is +Y for front and side.
* Images are ``(H, W, 3)`` float in [0, 1].
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: (screen x, screen y, depth towards the camera) rows of each view's rotation.
VIEWS = {
    "front": np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),
    "side": np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]),
    "top": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),
}
#: Light direction in camera space (towards the light): upper right, in front.
_LIGHT = np.array([0.35, 0.55, 0.76]) / np.linalg.norm([0.35, 0.55, 0.76])
#: Colour of untinted faces (a light clay) and of the background.
BASE_COLOR = (0.78, 0.74, 0.69)
BACKGROUND = (1.0, 1.0, 1.0)
#: Candidate pixels handled per rasteriser chunk (bounds the temporaries to ~200 MB).
_CHUNK = 1 << 22


def view_matrix(view: str) -> np.ndarray:
    """(3, 3) rotation world → camera (rows: screen x, screen y, depth towards the camera)."""
    if view not in VIEWS:
        raise ValueError(f"view must be one of {', '.join(VIEWS)}, got {view!r}")
    return VIEWS[view]


def _as_frames(frames, name="frames") -> np.ndarray:
    a = np.asarray(frames, dtype=np.float64)
    if a.ndim == 2:
        a = a[None]
    if a.ndim != 3 or a.shape[-1] != 3 or a.shape[1] == 0:
        raise ValueError(f"{name} must be (T, V, 3) or (V, 3), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contain NaN or inf")
    return a


def _as_faces(faces, v_count: int) -> np.ndarray:
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise ValueError(f"faces must be (F, 3) with F >= 1, got {f.shape}")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= v_count:
        raise ValueError(f"faces index vertices outside 0..{v_count - 1}")
    return f


# --------------------------------------------------------------------------- rasteriser


def shade(camera_vertices, faces, face_colors=None) -> np.ndarray:
    """Flat two-sided Lambert shading.

    Parameters
    ----------
    camera_vertices : (V, 3) float
        Vertices in camera space (see :func:`view_matrix`).
    faces : (F, 3) int
    face_colors : (F, 3) float in [0, 1], optional
        Unlit colour per face (default :data:`BASE_COLOR`).

    Returns
    -------
    (F, 3) float in [0, 1]
    """
    v = np.asarray(camera_vertices, np.float64)
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    e1, e2 = b - a, c - a
    n = np.stack([e1[:, 1] * e2[:, 2] - e1[:, 2] * e2[:, 1],
                  e1[:, 2] * e2[:, 0] - e1[:, 0] * e2[:, 2],
                  e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]], axis=1)  # np.cross is ~5x slower
    length = np.sqrt(np.einsum("ij,ij->i", n, n))
    lit = 0.32 + 0.68 * np.abs(n @ _LIGHT) / np.maximum(length, 1e-300)
    base = np.broadcast_to(np.asarray(BASE_COLOR if face_colors is None else face_colors, np.float64), (len(faces), 3))
    return np.clip(base * lit[:, None], 0.0, 1.0)


#: Bounding-box sizes (pixels) faces are grouped by in :func:`rasterize`.
_BUCKETS = np.array([1, 2, 3, 4, 5, 6, 8, 10, 12, 16, 20, 24, 32, 48, 64, 96, 128, 192, 256, 384, 512, 768, 1024])


def _bucket(n: np.ndarray) -> np.ndarray:
    """Each size rounded up to the next of :data:`_BUCKETS` (kept as is beyond the last)."""
    k = np.searchsorted(_BUCKETS, n)
    return np.where(k < len(_BUCKETS), _BUCKETS[np.minimum(k, len(_BUCKETS) - 1)], n)


def rasterize(pixels, depth, colors, height: int, width: int, background=BACKGROUND) -> np.ndarray:
    """Z-buffer triangles into an image (nearest = largest depth wins).

    Parameters
    ----------
    pixels : (F, 3, 2) float
        Vertex positions in pixel units: x right, y down; pixel (i, j) covers
        [j, j+1) × [i, i+1) and is sampled at its centre.
    depth : (F, 3) float
        Depth towards the camera per vertex (interpolated linearly).
    colors : (F, 3) float in [0, 1]
    height, width : int
    background : 3 floats

    Returns
    -------
    (height, width, 3) float64 image.
    """
    pixels = np.asarray(pixels, np.float64)
    depth = np.asarray(depth, np.float64)
    colors = np.asarray(colors, np.float64)
    x, y = pixels[..., 0], pixels[..., 1]
    area = (x[:, 1] - x[:, 0]) * (y[:, 2] - y[:, 0]) - (x[:, 2] - x[:, 0]) * (y[:, 1] - y[:, 0])
    # min/max of three columns elementwise: a reduction over a length-3 axis is ~10x slower
    x0, x1, x2 = x[:, 0], x[:, 1], x[:, 2]
    y0, y1, y2 = y[:, 0], y[:, 1], y[:, 2]
    j_lo = np.maximum(np.ceil(np.minimum(np.minimum(x0, x1), x2) - 0.5), 0).astype(np.int64)
    j_hi = np.minimum(np.floor(np.maximum(np.maximum(x0, x1), x2) - 0.5), width - 1).astype(np.int64)
    i_lo = np.maximum(np.ceil(np.minimum(np.minimum(y0, y1), y2) - 0.5), 0).astype(np.int64)
    i_hi = np.minimum(np.floor(np.maximum(np.maximum(y0, y1), y2) - 0.5), height - 1).astype(np.int64)
    nx, ny = j_hi - j_lo + 1, i_hi - i_lo + 1
    keep = (nx > 0) & (ny > 0) & (np.abs(area) > 1e-12)
    # Barycentric weights and depth are affine in the pixel centre: w = A·px + B·py + C per face.
    # Evaluated at the bbox corner once per face, then broadcast over (dy, dx) offsets.
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(keep, 1.0 / np.where(keep, area, 1.0), 0.0)
    ax_, bx_ = (y1 - y2) * inv, (x2 - x1) * inv  # w_a = ax_·px + bx_·py + c_a
    ay_, by_ = (y2 - y0) * inv, (x0 - x2) * inv  # w_b
    ca, cb = (x1 * y2 - x2 * y1) * inv, (x2 * y0 - x0 * y2) * inv
    za, zb, zc = depth[:, 0] - depth[:, 2], depth[:, 1] - depth[:, 2], depth[:, 2]
    px0, py0 = j_lo + 0.5, i_lo + 0.5
    wa0, wb0 = ax_ * px0 + bx_ * py0 + ca, ay_ * px0 + by_ * py0 + cb
    # z-buffer of packed keys (quantised depth << face bits | face): one np.maximum.at per batch
    face_bits = max(1, int(len(colors) - 1).bit_length())
    depth_bits = min(40, 62 - face_bits)
    z_lo, z_hi = (float(depth.min()), float(depth.max())) if depth.size else (0.0, 1.0)
    z_scale = (2.0**depth_bits - 1) / max(z_hi - z_lo, 1e-300)
    zkey = np.full(height * width, -1, dtype=np.int64)
    # Faces grouped by bbox size rounded up to a few sizes (the offsets past a face's own bbox
    # fall outside it, or outside the image, and are masked).
    gx, gy = _bucket(nx), _bucket(ny)
    idx = np.flatnonzero(keep)
    key = gx[idx] * 1_000_003 + gy[idx]
    order = np.argsort(key, kind="stable")
    idx, key = idx[order], key[order]
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    for s0, s1 in zip(starts, np.r_[starts[1:], len(idx)]):
        fx, fy = int(gx[idx[s0]]), int(gy[idx[s0]])
        per = max(1, _CHUNK // (fx * fy))
        for c0 in range(s0, s1, per):
            f = idx[c0 : min(c0 + per, s1)]
            dx = np.arange(fx, dtype=np.float64)[None, None, :]
            dy = np.arange(fy, dtype=np.float64)[None, :, None]
            wa = wa0[f, None, None] + ax_[f, None, None] * dx + bx_[f, None, None] * dy
            wb = wb0[f, None, None] + ay_[f, None, None] * dx + by_[f, None, None] * dy
            jj = j_lo[f, None, None] + np.arange(fx)[None, None, :]
            ii = i_lo[f, None, None] + np.arange(fy)[None, :, None]
            inside = (wa >= -1e-9) & (wb >= -1e-9) & (wa + wb <= 1.0 + 1e-9) & (jj < width) & (ii < height)
            z = zc[f, None, None] + wa * za[f, None, None] + wb * zb[f, None, None]
            q = np.clip((z[inside] - z_lo) * z_scale, 0, 2.0**depth_bits - 1).astype(np.int64)
            faces_in = np.broadcast_to(f[:, None, None], inside.shape)[inside]
            pix = (ii * width + jj)[inside]
            np.maximum.at(zkey, pix, (q << face_bits) | faces_in)
    image = np.empty((height * width, 3))
    image[:] = np.asarray(background, np.float64)
    hit = zkey >= 0
    image[hit] = colors[zkey[hit] & ((1 << face_bits) - 1)]
    return image.reshape(height, width, 3)


def render_panel(vertices, faces, view: str, window, height: int, face_colors=None, supersample: int = 2) -> np.ndarray:
    """One orthographic picture of one mesh pose.

    Parameters
    ----------
    vertices : (V, 3) float, metres, Y-up
    faces : (F, 3) int
    view : "front", "side" or "top"
    window : (x0, x1, y0, y1) float
        Screen-space rectangle shown (metres, in the view's screen axes).
    height : int
        Image height in pixels; the width follows the window's aspect.
    face_colors : (F, 3) float, optional
        Unlit colour per face.
    supersample : int
        Samples per pixel side (box-filtered).

    Returns
    -------
    (height, width, 3) float64 image.
    """
    x0, x1, y0, y1 = (float(w) for w in window)
    if not (x1 > x0 and y1 > y0):
        raise ValueError(f"window must have x1 > x0 and y1 > y0, got {window}")
    width = max(1, int(round(height * (x1 - x0) / (y1 - y0))))
    cam = np.asarray(vertices, np.float64) @ view_matrix(view).T
    s = supersample
    scale = height * s / (y1 - y0)
    tri = cam[faces]  # (F, 3, 3)
    pix = np.stack([(tri[..., 0] - x0) * scale, (y1 - tri[..., 1]) * scale], axis=-1)
    img = rasterize(pix, tri[..., 2], shade(cam, faces, face_colors), height * s, width * s)
    if s == 1:
        return img
    # box filter: sum the s×s sub-pixels with strided slices (a 5-D mean is ~10x slower)
    acc = np.zeros((height, width, 3))
    for di in range(s):
        for dj in range(s):
            acc += img[di::s, dj::s]
    return acc / (s * s)


def screen_bounds(frames, view: str) -> np.ndarray:
    """Per-frame screen-space bounding boxes.

    frames : (T, V, 3) or (V, 3) float → (T, 4) float64 ``(x0, x1, y0, y1)``.
    """
    cam = _as_frames(frames) @ view_matrix(view)[:2].T  # (T, V, 2)
    lo, hi = cam.min(axis=1), cam.max(axis=1)
    return np.stack([lo[:, 0], hi[:, 0], lo[:, 1], hi[:, 1]], axis=1)


def error_colors(errors, faces, vmax: float, cmap: str = "magma_r") -> np.ndarray:
    """Per-face colours of per-vertex errors: (V,) errors, (F, 3) faces → (F, 3) RGB.

    A face takes the mean of its vertices' errors; 0 … ``vmax`` spans the colour map
    (clipped at ``vmax``).  ``magma_r`` keeps small errors light.
    """
    from matplotlib import colormaps

    e = np.asarray(errors, np.float64)[faces].mean(axis=1)
    t = np.clip(e / max(float(vmax), 1e-300), 0.0, 1.0)
    # stay off the map's darkest tenth, where flat shading stops reading
    return colormaps[cmap](0.05 + 0.85 * t)[:, :3]


def draw_mesh(ax, vertices, faces, face_colors=None, view: str = "front", title: str | None = None,
              height: int = 240, window=None) -> None:
    """Render one mesh pose onto a matplotlib axis (imshow; axis turned off).

    vertices : (V, 3) metres, Y-up; faces : (F, 3); face_colors : (F, 3) optional;
    window : (x0, x1, y0, y1) screen rectangle (default: the mesh's bounds, square, 5 % margin).
    """
    v = _as_frames(vertices, "vertices")[0]
    f = _as_faces(faces, len(v))
    if window is None:
        b = screen_bounds(v, view)[0]
        cx, cy = (b[0] + b[1]) / 2, (b[2] + b[3]) / 2
        r = max(b[1] - b[0], b[3] - b[2], 1e-9) / 2 * 1.05
        window = (cx - r, cx + r, cy - r, cy + r)
    img = render_panel(v, f, view, window, height, face_colors)
    ax.imshow(img, extent=(window[0], window[1], window[2], window[3]), interpolation="antialiased")
    ax.set_axis_off()
    if title:
        ax.set_title(title, fontsize=7)


# --------------------------------------------------------------------------- contact sheets


def _check_rows(rows, errors):
    if not rows:
        raise ValueError("rows must hold at least one (title, frames, faces) row")
    out, t_count = [], None
    for k, row in enumerate(rows):
        try:
            title, frames, faces = row
        except (TypeError, ValueError):
            raise ValueError(f"row {k} must be (title, frames, faces)") from None
        fr = _as_frames(frames, f"row {k} frames")
        fa = _as_faces(faces, fr.shape[1])
        if t_count is None:
            t_count = len(fr)
        elif len(fr) != t_count:
            raise ValueError(f"row {k} has {len(fr)} frames, row 0 has {t_count}")
        out.append((str(title), fr, fa))
    errs = [None] * len(out)
    if errors is not None:
        if len(errors) != len(out):
            raise ValueError(f"errors must hold one entry per row ({len(out)}), got {len(errors)}")
        for k, e in enumerate(errors):
            if e is None:
                continue
            e = np.asarray(e, np.float64)
            if e.shape != out[k][1].shape[:2]:
                raise ValueError(f"errors of row {k} must be (T, V) = {out[k][1].shape[:2]}, got {e.shape}")
            if not np.isfinite(e).all() or (e < 0).any():
                raise ValueError(f"errors of row {k} must be finite and non-negative")
            errs[k] = e
    return out, errs, t_count


def _windows(rows, view: str, margin: float = 0.04, shared: bool = False):
    """Screen windows (R, T, 4) of one view.

    Each row (one character) gets its own scale and vertical range, shared by its frames, so a
    1.8 m character and a 4.5 m one both fill their panels' height (the row titles give each
    panel's height, :func:`contact_sheet`); ``shared``: one scale and one vertical range for every panel (sizes compare
    across rows).  Each panel is centred horizontally on its own mesh."""
    bounds = np.stack([screen_bounds(fr, view) for _, fr, _ in rows])  # (R, T, 4)
    if shared:
        y0 = np.full(len(rows), bounds[..., 2].min())
        y1 = np.full(len(rows), bounds[..., 3].max())
        wide = np.full(len(rows), (bounds[..., 1] - bounds[..., 0]).max())
    else:
        y0, y1 = bounds[..., 2].min(axis=1), bounds[..., 3].max(axis=1)
        wide = (bounds[..., 1] - bounds[..., 0]).max(axis=1)
    tall = np.maximum(y1 - y0, 1e-9)
    wide = np.maximum(wide, 0.3 * tall)
    pad = margin * tall
    half = wide / 2 + pad
    cx = (bounds[..., 0] + bounds[..., 1]) / 2
    win = np.empty(bounds.shape)
    win[..., 0], win[..., 1] = cx - half[:, None], cx + half[:, None]
    win[..., 2], win[..., 3] = (y0 - pad)[:, None], (y1 + pad)[:, None]
    return win


def _panel_width(window, height: int) -> int:
    """Pixel width of a panel of ``height`` pixels showing ``window`` (as :func:`render_panel` makes it)."""
    x0, x1, y0, y1 = (float(w) for w in window)
    return max(1, int(round(height * (x1 - x0) / (y1 - y0))))


def _to_uint8(img) -> np.ndarray:
    """A float [0, 1] image as uint8 (a panel kept for the sheet: 8x smaller than float64)."""
    return (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def _atomic_save(output: Path, save) -> None:
    """Call ``save(tmp_path)`` on a temporary file next to ``output``, then rename it over ``output``."""
    from .atomic_io import write_atomically

    write_atomically(output, save)


#: Most pixels a contact sheet (every picture of a GIF together) may hold: about 1 GB of memory at the peak.
MAX_PIXELS = 40_000_000
#: Most pixels on either side of one picture (matplotlib's Agg canvas stops at 2**16).
MAX_SIDE = 32_000
#: Row titles wrap (and a single longer word is cut) past this many pixels, or 2.5 panel heights if wider.
MAX_LABEL_WIDTH = 300


class PictureTooLarge(ValueError):
    """The requested picture exceeds :data:`MAX_PIXELS` / :data:`MAX_SIDE` (found before drawing)."""


def _metres(x: float) -> str:
    """A length for a row title: ``1.8 m``, ``0.031 m``, ``120 m``."""
    return f"{float(x):.2g} m" if x < 100 else f"{float(x):.0f} m"


_RENDERER = {}


def text_width(text: str, fontsize: float, dpi: int = 100) -> float:
    """Width in pixels of the widest line of ``text`` drawn by Agg at ``fontsize`` points (DejaVu Sans)."""
    from matplotlib.backends.backend_agg import RendererAgg
    from matplotlib.font_manager import FontProperties

    renderer = _RENDERER.get(dpi)
    if renderer is None:
        renderer = _RENDERER[dpi] = RendererAgg(1, 1, dpi)
    prop = FontProperties(size=fontsize)
    return max(renderer.get_text_width_height_descent(ln, prop, ismath=False)[0] if ln else 0.0
               for ln in str(text).split("\n"))


def fit_text(text: str, fontsize: float, width: float) -> str:
    """``text`` wrapped at spaces to lines at most ``width`` pixels wide (as :func:`text_width` measures);
    a single word wider than that keeps its start and is cut with an ellipsis."""
    out = []
    for part in str(text).split("\n"):
        line = ""
        for word in part.split(" "):
            joined = f"{line} {word}" if line else word
            if line and text_width(joined, fontsize) > width:
                out.append(line)
                line = word
            else:
                line = joined
        out.append(line)
    for k, line in enumerate(out):
        if text_width(line, fontsize) > width:
            lo, hi = 0, len(line)  # longest prefix that fits with the ellipsis
            while lo < hi:
                mid = (lo + hi + 1) // 2
                lo, hi = (mid, hi) if text_width(line[:mid] + "…", fontsize) <= width else (lo, mid - 1)
            out[k] = line[:lo] + "…"
    return "\n".join(out)


def fs_of(panel_height: int) -> float:
    """Font size (points) of the captions of a sheet of ``panel_height``-pixel panels."""
    return max(6.0, panel_height / 26)


def _figure_image(fig) -> np.ndarray:
    """(H, W, 3) uint8 pixels of a matplotlib Figure (drawn with Agg, no pyplot state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def _to_pil(rgb: np.ndarray, colors: int = 256):
    """(H, W, 3) uint8 → a palette image (small PNGs, and what GIF needs)."""
    from PIL import Image

    return Image.fromarray(rgb).quantize(colors=colors, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)


def contact_sheet(rows, output, frame_labels=None, views=("front", "side"), errors=None, *,
                  error_label: str = "error", error_max: float | None = None, panel_height: int = 200,
                  fps: float = 8.0, title: str | None = None, scale: str = "row"):
    """Write a contact sheet (``.png``) or an animation (``.gif``) of mesh sequences.

    Parameters
    ----------
    rows : list of (title, frames, faces)
        ``title`` str; ``frames`` (T, V, 3) float, metres, Y-up (every row the same T;
        V may differ per row); ``faces`` (F, 3) int.
    output : str or os.PathLike
        ``.png``: one picture, a column per frame and, per view, one line of
        panels per row (rows of the same view are adjacent).  ``.gif``: one
        picture per frame, the rows side by side, one line per view.
        Written atomically (temporary file, then rename).
    frame_labels : list of T str, optional
        Column (PNG) or picture (GIF) captions; default ``"frame k"``.
    views : sequence of "front" / "side" / "top"
    errors : list (one per row) of (T, V) float or None, optional
        Per-vertex error; rows that have one are coloured by it (0 … ``error_max``,
        shared by every row) and a colour bar labelled ``error_label`` is drawn.
    error_max : float, optional
        Top of the colour scale (default: the largest error given).
    panel_height : int
        Pixels per panel; the width follows the widest pose of the view.
    fps : float
        GIF playback rate.
    title : str, optional
        Caption above the sheet.

    scale : "row" or "shared"
        ``"row"`` (default): every row (one character) has its own scale and vertical range,
        shared by its frames and views, so characters of very different sizes all fill their
        panels; each row's title gives its panel's height in metres ("panel 2.7 m": the row's
        vertical extent on screen over all its frames in that view, Y in front and side, depth from
        the top; it moves with the pose and is not the character's height; a GIF's column titles
        give the first view's).  ``"shared"``: one scale and one vertical
        range for every panel of a view (sizes compare across rows).  Either way each panel
        is centred horizontally on its own mesh, so travelling characters stay in frame.

    The picture's size is checked before any panel is drawn: over :data:`MAX_PIXELS` pixels in
    all (every GIF picture counted) or :data:`MAX_SIDE` on a side is a :class:`PictureTooLarge`.

    Returns
    -------
    pathlib.Path of the written file.

    Raises
    ------
    ValueError
        Bad shapes, non-finite values, unknown view or output suffix; :class:`PictureTooLarge`.
    """
    output = Path(output)
    kind = output.suffix.lower()
    if kind not in (".png", ".gif"):
        raise ValueError(f"output must end in .png or .gif, got {output.name!r}")
    views = tuple(views)
    for v in views:
        view_matrix(v)
    if not views:
        raise ValueError("views must name at least one view")
    rows, errs, t_count = _check_rows(rows, errors)
    labels = [f"frame {k}" for k in range(t_count)] if frame_labels is None else [str(s) for s in frame_labels]
    if len(labels) != t_count:
        raise ValueError(f"frame_labels must hold {t_count} labels, got {len(labels)}")
    has_err = any(e is not None for e in errs)
    vmax = None
    if has_err:
        vmax = float(error_max) if error_max is not None else max(float(e.max()) for e in errs if e is not None)
        if not np.isfinite(vmax) or vmax <= 0:
            vmax = 1e-9
    panel_height = int(panel_height)
    if scale not in ("row", "shared"):
        raise ValueError(f"scale must be 'row' or 'shared', got {scale!r}")
    wins = [_windows(rows, v, shared=scale == "shared") for v in views]
    widths = np.array([[[_panel_width(w, panel_height) for w in win[r]] for r in range(len(rows))]
                       for win in wins])  # (views, rows, T): what render_panel will make

    dpi = 100
    fs = fs_of(panel_height)
    pad = int(np.ceil(0.6 * fs * dpi / 72))  # pixels between a row title and the figure's edge / the panels
    bar_w = int(0.55 * panel_height) if has_err else 0
    # Row titles measured as drawn, never cut by the figure's edge: the title strip widens to the
    # longest line (words wrapped, a single word over MAX_LABEL_WIDTH cut with an ellipsis).
    max_label = max(MAX_LABEL_WIDTH, 2.5 * panel_height)
    if scale == "row":  # each row has its own scale: say how tall its panel is (no line break inside "· panel 1.8 m")
        def size(fr, view):  # the frames' vertical extent on screen in this view (Y in front / side, Z from the top)
            b = screen_bounds(fr, view)
            return "panel\u00a0" + _metres(b[:, 3].max() - b[:, 2].min()).replace(" ", "\u00a0")

        sizes = {view: [size(fr, view) for _, fr, _ in rows] for view in views}
        png_names = {view: [f"{rt}\u00a0·\u00a0{z}" for (rt, _, _), z in zip(rows, sizes[view])] for view in views}
        names = [f"{rt}\n{z}" for (rt, _, _), z in zip(rows, sizes[views[0]])]  # GIF column titles: the first view's
    else:
        png_names = {view: [rt for rt, _, _ in rows] for view in views}
        names = [rt for rt, _, _ in rows]
    png_lines = [fit_text(f"{name}\n{view}", fs, max_label) for view in views for name in png_names[view]]
    label_w = int(max(0.6 * panel_height, 90.0,
                      max(text_width(t, fs) for t in (png_lines if kind == ".png" else views)) + 2 * pad))
    line_px = fs * dpi / 72 * 1.5  # pixels per line of text

    def layout(col_w, col_titles, caption, n_lines):
        """(column titles fitted, head height, figure width, figure height) of one picture."""
        col_lines = [fit_text(t, fs, max(w - pad, 4 * fs)) for t, w in zip(col_titles, col_w)]
        n_head = max(t.count("\n") + 1 for t in col_lines)
        head = int(line_px * (n_head + (1.1 if caption else 0.0) + 0.2)) + 4
        return col_lines, head, label_w + int(sum(col_w)) + bar_w + 8, head + n_lines * panel_height + 8

    if kind == ".png":  # a column per frame; a line per (view, row)
        cells = [[(vi, r, t) for t in range(t_count)] for vi in range(len(views)) for r in range(len(rows))]
        pictures = [(cells, labels, png_lines, title)]
    else:  # a picture per frame: a column per row, a line per view
        pictures = [([[(vi, r, t) for r in range(len(rows))] for vi in range(len(views))], names, list(views),
                     f"{title} · {labels[t]}" if title else labels[t]) for t in range(t_count)]
    plans = []
    for cells, col_titles, line_titles, caption in pictures:
        col_w = [max(int(widths[vi, r, t]) for vi, r, t in (line[k] for line in cells)) for k in range(len(cells[0]))]
        plans.append((cells, col_w, line_titles, caption, layout(col_w, col_titles, caption, len(cells))))
    fig_w = max(p[4][2] for p in plans)
    fig_h = max(p[4][3] for p in plans)
    total = fig_w * fig_h * len(plans)
    if total > MAX_PIXELS or max(fig_w, fig_h) > MAX_SIDE:
        what = "picture" if kind == ".png" else f"{len(plans)} pictures"
        raise PictureTooLarge(
            f"the {what} would be {fig_w}×{fig_h} pixels{' each' if kind == '.gif' else ''} ({total / 1e6:.0f} "
            f"million; at most {MAX_PIXELS / 1e6:.0f} million, {MAX_SIDE} on a side): draw fewer frames, rows or "
            "views, or smaller panels")

    from matplotlib.figure import Figure

    def compose(cells, col_w, line_titles, caption, fitted):
        """One picture (``fig_h`` × ``fig_w`` RGB uint8): matplotlib draws the text and colour bar on a
        blank figure, then each panel is rendered and pasted in place, pixel for pixel, one at a time
        (no panel is kept, nothing of the picture's size goes through matplotlib's image pipeline)."""
        col_lines, head, _, _ = fitted
        n_l = len(cells)
        fig = Figure(figsize=(fig_w / dpi, fig_h / dpi), dpi=dpi, facecolor="white")
        x = label_w
        for c in range(len(col_w)):
            fig.text((x + col_w[c] / 2) / fig_w, 1 - (head - 3) / fig_h, col_lines[c],
                     ha="center", va="bottom", fontsize=fs)
            x += col_w[c]
        for ln, text in enumerate(line_titles):
            fig.text((label_w - pad) / fig_w, 1 - (head + (ln + 0.5) * panel_height) / fig_h, text,
                     ha="right", va="center", fontsize=fs)
        if caption:
            fig.text(0.5, 1 - 3 / fig_h, fit_text(caption, fs * 1.15, fig_w - 2 * pad), ha="center", va="top",
                     fontsize=fs * 1.15)
        if has_err:
            from matplotlib import colormaps
            from matplotlib.cm import ScalarMappable
            from matplotlib.colors import ListedColormap, Normalize

            cm = ListedColormap(colormaps["magma_r"](np.linspace(0.05, 0.9, 256)))
            bar_h = min(n_l * panel_height * 0.8, 2.5 * panel_height)
            cax = fig.add_axes(((x + 0.12 * panel_height) / fig_w, 1 - (head + bar_h) / fig_h,
                                0.07 * panel_height / fig_w, bar_h / fig_h))
            cb = fig.colorbar(ScalarMappable(Normalize(0, vmax), cm), cax=cax)
            cb.ax.tick_params(labelsize=fs * 0.85)
            cb.set_label(error_label, fontsize=fs * 0.9)
        drawn = _figure_image(fig)
        del fig
        if drawn.shape[:2] == (fig_h, fig_w):
            rgb = drawn
        else:  # Agg rounds the figure size: pad or crop to the planned one
            rgb = np.full((fig_h, fig_w, 3), 255, np.uint8)
            h, w = min(fig_h, drawn.shape[0]), min(fig_w, drawn.shape[1])
            rgb[:h, :w] = drawn[:h, :w]
        del drawn
        x = label_w
        for c in range(len(col_w)):
            for ln in range(n_l):
                vi, r, t = cells[ln][c]
                _, fr, fa = rows[r]
                colors = None if errs[r] is None else error_colors(errs[r][t], fa, vmax)
                img = _to_uint8(render_panel(fr[t], fa, views[vi], wins[vi][r, t], panel_height, colors))
                x0, y0 = x + (col_w[c] - img.shape[1]) // 2, head + ln * panel_height
                rgb[y0 : y0 + img.shape[0], x0 : x0 + img.shape[1]] = img
            x += col_w[c]
        return rgb

    if kind == ".png":
        rgb = compose(*plans[0][:4], plans[0][4])
        _atomic_save(output, lambda p: _to_pil(rgb).save(p, format="PNG", optimize=True))
    else:
        frames = [_to_pil(compose(*plan[:4], plan[4])) for plan in plans]  # one RGB picture alive at a time
        duration = int(round(1000.0 / max(float(fps), 0.1)))

        def save_gif(p):
            frames[0].save(p, format="GIF", save_all=True, append_images=frames[1:], duration=duration, loop=0,
                           disposal=1)

        _atomic_save(output, save_gif)
    return output
