"""Headless renderings of exploration results (paper Figures 10-12).

Matplotlib's Agg canvas only: no ``pyplot``, no global state, no display needed, safe in
worker threads.  Meshes are drawn as ``mpl_toolkits.mplot3d`` ``Poly3DCollection`` with a
simple Lambert shading; meshes with more than ``max_faces`` faces are drawn from a seeded
random subset of their faces (highlighted faces first; edges drawn in the face colour close
the pin holes), so a gallery renders in seconds.  Galleries of labels and colour fields
(:func:`label_figure`, :func:`render_colours`) draw every face up to ``FULL_FACES`` per mesh
(beyond it a per-part subsample that keeps every part).

The synthetic collections are +Y up; the view looks at the front-left from above.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Patch
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from ..errors import InputError

__all__ = ["FULL_FACES", "MAX_FACES", "draw_faces", "label_figure", "label_palette",
           "render_colours", "render_gallery", "scatter_plot", "subsample_parts"]

MAX_FACES = 4000
#: Faces per mesh that label and colour galleries draw in full (a per-part subsample above).
FULL_FACES = 50_000
#: Faces every part keeps at least when a labelled mesh is subsampled.
MIN_PART_FACES = 200
_BASE = np.array([0.72, 0.74, 0.78])
_HIGHLIGHT = np.array([0.90, 0.33, 0.10])
_LIGHT = np.array([0.35, 0.8, 0.5]) / np.linalg.norm([0.35, 0.8, 0.5])


def _figure(width: float, height: float, dpi: int):
    fig = Figure(figsize=(width, height), dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def _mesh_arrays(mesh):
    """(vertices, faces) of a Shape, trimesh, dict or pair."""
    if hasattr(mesh, "vertices") and hasattr(mesh, "faces"):
        V, F = mesh.vertices, mesh.faces
    elif isinstance(mesh, dict):
        V, F = mesh["vertices"], mesh["faces"]
    else:
        V, F = mesh
    V = np.asarray(V, dtype=float)
    F = np.asarray(F, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
        raise InputError(f"a mesh needs vertices (n, 3) and faces (f, 3), got {V.shape}, "
                         f"{F.shape}")
    if F.size and (F.min() < 0 or F.max() >= len(V)):
        raise InputError("mesh faces index vertices out of range")
    return V, F


def _mask(h, n_faces: int) -> np.ndarray | None:
    if h is None:
        return None
    h = np.asarray(h)
    if h.dtype == bool:
        if h.shape != (n_faces,):
            raise InputError(f"highlight mask has shape {h.shape}, mesh has {n_faces} faces")
        return h
    m = np.zeros(n_faces, dtype=bool)
    ids = h.astype(np.int64).ravel()
    if ids.size and (ids.min() < 0 or ids.max() >= n_faces):
        raise InputError(f"highlight face ids out of range 0..{n_faces - 1}")
    m[ids] = True
    return m


def _subsample(n_faces: int, mask, max_faces: int, seed: int) -> np.ndarray:
    if n_faces <= max_faces:
        return np.arange(n_faces)
    rng = np.random.default_rng(seed)
    if mask is None or not mask.any():
        return np.sort(rng.choice(n_faces, max_faces, replace=False))
    hi, lo = np.flatnonzero(mask), np.flatnonzero(~mask)
    n_hi = min(hi.size, max_faces // 2)
    n_lo = min(lo.size, max_faces - n_hi)
    return np.sort(np.concatenate([rng.choice(hi, n_hi, replace=False),
                                   rng.choice(lo, n_lo, replace=False)]))


def _draw_mesh(ax, V, F, mask, *, max_faces: int, seed: int, elev: float, azim: float):
    keep = _subsample(len(F), mask, max_faces, seed)
    col = np.tile(_BASE, (len(keep), 1))
    if mask is not None:
        col[mask[keep]] = _HIGHLIGHT
    draw_faces(ax, V, F, keep, col, elev=elev, azim=azim)


def draw_faces(ax, V, F, keep, colors, *, elev: float = 20.0, azim: float = -60.0) -> None:
    """Draw faces ``F[keep]`` of a +Y-up mesh with per-face ``colors`` (len(keep), 3),
    two-sided Lambert shading, on a 3-D axis with equal aspect and no frame."""
    n_all = len(F)
    F = F[keep]
    # Plot coordinates: x -> x, -z -> y (depth), y -> z (up) for +Y-up meshes.
    P = V[:, [0, 2, 1]] * np.array([1.0, -1.0, 1.0])
    tri = P[F]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    shade = 0.35 + 0.65 * np.abs(n @ _LIGHT)  # two-sided Lambert
    col = np.clip(np.asarray(colors, dtype=float) * shade[:, None], 0, 1)
    # Edges in the face colour close the pin holes a face subsample leaves, and the
    # anti-aliasing seams between the faces of a full mesh (thinner).
    lw = 0.25 if len(keep) == n_all else 0.6
    pc = Poly3DCollection(tri, facecolors=col, edgecolors=col if lw else "none", linewidths=lw)
    ax.add_collection3d(pc)
    lo, hi = P.min(axis=0), P.max(axis=0)
    c, r = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 1e-9)
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(c[2] - r, c[2] + r)
    ax.set_box_aspect((1, 1, 1))
    ax.view_init(elev=elev, azim=azim)
    ax.set_axis_off()


def render_gallery(
    meshes: Sequence,
    titles: Sequence[str],
    path: str | Path,
    *,
    highlight=None,
    ncols: int | None = None,
    max_faces: int = MAX_FACES,
    panel: float = 2.6,
    dpi: int = 100,
    elev: float = 20.0,
    azim: float = -60.0,
    suptitle: str | None = None,
    seed: int = 0,
) -> Path:
    """Draw meshes in a grid (query first, then ranked results) into a PNG.

    Parameters
    ----------
    meshes : sequence
        Shapes, trimesh meshes, ``{"vertices", "faces"}`` dicts or ``(V, F)`` pairs.
    titles : sequence of str
        One per mesh.
    path : str or Path
        PNG to write (parent folders created).
    highlight : array_like or sequence, optional
        Faces to colour: one face-id array / boolean mask for ``meshes[0]`` (the query's
        ROI), or a sequence with one entry (None, ids or mask) per mesh.
    ncols : int, optional
        Panels per row (default min(n, 5)).
    max_faces : int
        Faces drawn per mesh at most (seeded subsample beyond).

    Returns
    -------
    Path
    """
    meshes = list(meshes)
    titles = [str(t) for t in titles]
    if not meshes:
        raise InputError("render_gallery: no meshes")
    if len(titles) != len(meshes):
        raise InputError(f"{len(titles)} titles for {len(meshes)} meshes")
    if isinstance(max_faces, bool) or int(max_faces) < 1:
        raise InputError(f"max_faces must be a positive integer, got {max_faces!r}")
    arrays = [_mesh_arrays(m) for m in meshes]
    if highlight is None:
        hl = [None] * len(meshes)
    elif (isinstance(highlight, Sequence) and not isinstance(highlight, np.ndarray)
          and len(highlight) == len(meshes)
          and all(h is None or np.ndim(h) == 1 for h in highlight)
          and not all(np.isscalar(h) for h in highlight)):
        hl = list(highlight)
    else:
        hl = [highlight] + [None] * (len(meshes) - 1)
    masks = [_mask(h, len(F)) for h, (_, F) in zip(hl, arrays, strict=True)]
    n = len(meshes)
    ncols = min(n, 5) if ncols is None else max(1, min(int(ncols), n))
    nrows = (n + ncols - 1) // ncols
    head = 0.5 if suptitle else 0.0  # inches above the panels for the title
    height = panel * nrows + head
    fig = _figure(panel * ncols, height, dpi)
    for k, ((V, F), m, title) in enumerate(zip(arrays, masks, titles, strict=True)):
        ax = fig.add_subplot(nrows, ncols, k + 1, projection="3d")
        _draw_mesh(ax, V, F, m, max_faces=int(max_faces), seed=seed + k, elev=elev, azim=azim)
        ax.set_title(title, fontsize=8)
    if suptitle:
        fig.suptitle(suptitle, fontsize=10)
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.01,
                        top=1 - (head + 0.25) / height if suptitle else 0.97,
                        wspace=0.02, hspace=0.12)
    return _save(fig, path)


def scatter_plot(
    points2d,
    labels,
    path: str | Path,
    *,
    names: Sequence[str] | None = None,
    marks: dict | None = None,
    xlabel: str = "",
    ylabel: str = "",
    title: str = "",
    dpi: int = 110,
) -> Path:
    """Scatter plot of 2-D points coloured by label (Figure 11/12-style).

    Parameters
    ----------
    points2d : array_like, shape (N, 2)
    labels : sequence, length N
        Class per point (any hashable; one colour each, with a legend).
    path : str or Path
        PNG to write.
    names : sequence of str, optional
        Text next to each point (shape ids).
    marks : dict, optional
        ``{name: (x, y)}`` extra labelled star markers (e.g. the endpoints a and b).

    Returns
    -------
    Path
    """
    P = np.asarray(points2d, dtype=float)
    if P.ndim != 2 or P.shape[1] != 2:
        raise InputError(f"points2d must have shape (N, 2), got {P.shape}")
    if not np.all(np.isfinite(P)):
        raise InputError("points2d holds NaN or inf")
    labels = list(labels)
    if len(labels) != len(P):
        raise InputError(f"{len(labels)} labels for {len(P)} points")
    if names is not None and len(names) != len(P):
        raise InputError(f"{len(names)} names for {len(P)} points")
    fig = _figure(6.4, 4.8, dpi)
    ax = fig.add_subplot(1, 1, 1)
    uniq = sorted(set(labels), key=str)
    cmap = colormaps["tab10" if len(uniq) <= 10 else "tab20"]
    lab = np.array([uniq.index(x) for x in labels], dtype=int)
    for q, u in enumerate(uniq):
        sel = lab == q
        ax.scatter(P[sel, 0], P[sel, 1], s=36, color=cmap(q % cmap.N), label=str(u),
                   edgecolors="k", linewidths=0.4)
    if names is not None:
        for (x, y), s in zip(P, names, strict=True):
            ax.annotate(str(s), (x, y), xytext=(3, 3), textcoords="offset points", fontsize=6)
    for s, (x, y) in (marks or {}).items():
        ax.scatter([x], [y], marker="*", s=160, color="k", zorder=5)
        ax.annotate(str(s), (x, y), xytext=(4, -10), textcoords="offset points", fontsize=8,
                    weight="bold")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.grid(True, alpha=0.3)
    if len(uniq) <= 20:
        ax.legend(fontsize=7, loc="best", framealpha=0.8)
    fig.tight_layout()
    return _save(fig, path)


def _save(fig, path) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, format="png")
    return p


def label_palette(n: int) -> np.ndarray:
    """(max(n, 1), 3) RGB: tab10 for up to 10 labels, else tab20 (cycled)."""
    cmap = colormaps["tab10" if n <= 10 else "tab20"]
    return np.array([cmap(k % cmap.N)[:3] for k in range(max(int(n), 1))])


def subsample_parts(labels, max_faces: int, seed: int = 0) -> np.ndarray:
    """Face indices to draw of a labelled mesh: all of them up to ``max_faces``, else a
    seeded subsample of each label in proportion to its size, every label keeping at least
    ``min(its faces, MIN_PART_FACES)`` (small parts do not vanish)."""
    lab = np.asarray(labels).ravel()
    n = lab.size
    if n <= max_faces:
        return np.arange(n)
    rng = np.random.default_rng(seed)
    keep = []
    for u in np.unique(lab):
        idx = np.flatnonzero(lab == u)
        q = max(min(idx.size, MIN_PART_FACES), int(round(max_faces * idx.size / n)))
        keep.append(idx if q >= idx.size else rng.choice(idx, q, replace=False))
    return np.sort(np.concatenate(keep))


def _face_gallery(arrays, faces, titles, *, ncols, panel: float, dpi: int, suptitle,
                  legend_rows: int = 0, elev: float = 20.0, azim: float = -60.0):
    """A Figure with one 3-D panel per mesh: ``faces[k] = (keep, colours)`` of mesh k;
    ``legend_rows`` rows of room kept under the panels for a figure legend."""
    n = len(arrays)
    nrows = (n + ncols - 1) // ncols
    head = 0.5 if suptitle else 0.0  # inches above the panels for the title
    foot = 0.22 * legend_rows + (0.1 if legend_rows else 0.0)
    height = panel * nrows + head + foot
    fig = _figure(panel * ncols, height, dpi)
    for k, ((V, F), (keep, col), title) in enumerate(zip(arrays, faces, titles, strict=True)):
        ax = fig.add_subplot(nrows, ncols, k + 1, projection="3d")
        draw_faces(ax, V, F, keep, col, elev=elev, azim=azim)
        ax.set_title(str(title), fontsize=8)
    if suptitle:
        fig.suptitle(suptitle, fontsize=10)
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.01 + foot / height,
                        top=1 - (head + 0.25) / height,
                        wspace=0.02, hspace=0.12)
    return fig


def _label_name(names, k: int) -> str:
    if k < 0:
        return "unlabelled"
    if names:
        for key in (k, str(k)):
            if key in names:
                return str(names[key])
    return f"part {k}"


def label_figure(meshes, labels, titles, *, n_labels: int, names=None,
                 ncols: int | None = None, suptitle: str | None = None, panel: float = 2.6,
                 dpi: int = 100, max_faces: int = FULL_FACES, seed: int = 0,
                 legend: bool = True) -> Figure:
    """The Figure of :func:`fmapflow.apps.coseg_io.render_labels`: meshes with every face
    coloured by its label (-1: grey) and a legend of the labels shown, named by ``names``
    (``{label: name}``, int or str keys; ``part k`` for labels without a name)."""
    meshes = list(meshes)
    if not meshes:
        raise InputError("render_labels: no meshes")
    if isinstance(max_faces, bool) or int(max_faces) < 1:
        raise InputError(f"max_faces must be a positive integer, got {max_faces!r}")
    pal = label_palette(n_labels)
    arrays, faces, shown = [], [], set()
    for k, (mesh, lab, title) in enumerate(zip(meshes, labels, titles, strict=True)):
        V, F = _mesh_arrays(mesh)
        lab = np.asarray(lab, dtype=np.int64)
        if lab.shape != (len(F),):
            raise InputError(f"{title}: {lab.size} labels for {len(F)} faces")
        keep = subsample_parts(lab, int(max_faces), seed + k)
        lk = lab[keep]
        col = np.where((lk >= 0)[:, None], pal[np.clip(lk, 0, len(pal) - 1)], _BASE)
        arrays.append((V, F))
        faces.append((keep, col))
        shown.update(int(x) for x in np.unique(lab))
    n = len(meshes)
    ncols = min(n, 4) if ncols is None else max(1, min(int(ncols), n))
    order = sorted(x for x in shown if x >= 0) + ([-1] if -1 in shown else [])
    per_row = max(1, min(len(order), 2 * ncols))
    rows = (len(order) + per_row - 1) // per_row if legend and order else 0
    fig = _face_gallery(arrays, faces, titles, ncols=ncols, panel=panel, dpi=dpi,
                        suptitle=suptitle, legend_rows=rows)
    if rows:
        handles = [Patch(facecolor=_BASE if x < 0 else pal[min(x, len(pal) - 1)],
                         edgecolor="none", label=_label_name(names, x)) for x in order]
        fig.legend(handles=handles, loc="lower center", ncol=per_row, fontsize=8,
                   frameon=False, handlelength=1.2, columnspacing=1.2,
                   bbox_to_anchor=(0.5, 0.0))
    return fig


def _face_colours(col, V, F, title) -> np.ndarray:
    """Per-face RGB from per-vertex (mean of the corners) or per-face colours; NaN: grey."""
    col = np.asarray(col, dtype=float)
    if col.ndim != 2 or col.shape[1] != 3 or len(col) not in (len(V), len(F)):
        raise InputError(f"{title}: colours of shape {col.shape} for {len(V)} vertices and "
                         f"{len(F)} faces (need (n, 3) per vertex or per face)")
    fc = col[F].mean(axis=1) if len(col) == len(V) and len(V) != len(F) else col
    return np.clip(np.where(np.isfinite(fc), fc, _BASE), 0.0, 1.0)


def render_colours(meshes: Sequence, colours: Sequence, titles: Sequence[str],
                   path: str | Path, *, ncols: int | None = None, suptitle: str | None = None,
                   panel: float = 2.6, dpi: int = 100, max_faces: int = FULL_FACES,
                   seed: int = 0) -> Path:
    """A gallery of meshes coloured by RGB fields (in [0, 1]; NaN: grey) into a PNG.

    Parameters
    ----------
    meshes : sequence
        Shapes, trimesh meshes, ``{"vertices", "faces"}`` dicts or ``(V, F)`` pairs.
    colours : sequence of array_like, each (n_vertices, 3) or (n_faces, 3)
        Per-vertex colours (a face gets the mean of its corners) or per-face colours.
    titles : sequence of str
    path : str or Path
        PNG to write (parent folders created).
    max_faces : int
        Faces drawn per mesh in full (a seeded subsample beyond).
    """
    meshes = list(meshes)
    if not meshes:
        raise InputError("render_colours: no meshes")
    if isinstance(max_faces, bool) or int(max_faces) < 1:
        raise InputError(f"max_faces must be a positive integer, got {max_faces!r}")
    arrays, faces = [], []
    for k, (mesh, col, title) in enumerate(zip(meshes, colours, titles, strict=True)):
        V, F = _mesh_arrays(mesh)
        fc = _face_colours(col, V, F, title)
        keep = _subsample(len(F), None, int(max_faces), seed + k)
        arrays.append((V, F))
        faces.append((keep, fc[keep]))
    n = len(meshes)
    ncols = min(n, 5) if ncols is None else max(1, min(int(ncols), n))
    fig = _face_gallery(arrays, faces, titles, ncols=ncols, panel=panel, dpi=dpi,
                        suptitle=suptitle)
    return _save(fig, path)
