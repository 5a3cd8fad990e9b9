"""A browser view of a finished run (``fmapflow view``): one self-contained HTML page.

The page (``OUT/index.html``, no server and no network needed) shows

* the collection laid out by descriptor: the first two principal components of the D2
  descriptors, one point per shape coloured by its level-1 group, the id on hover;
* up to ``max_shapes`` shapes (spread ones, by farthest-point sampling of the descriptors,
  when there are more) in 3-D viewers, coloured by a co-segmentation (``fmapflow coseg
  --out`` folder) or else by the template's colour field (xyz as RGB) carried by the
  network (:meth:`~fmapflow.workflow.stored.StoredNetwork.transfer_field`);
* point transfer: clicking a shape snaps to the nearest of its ``pickable`` farthest-point
  vertices and puts a marker on its image on every other viewer.  The images are
  precomputed here with :meth:`~fmapflow.workflow.stored.StoredNetwork.transfer` and
  embedded as JSON (``pick`` of every shape: file vertex ids; ``images[t]``: the target
  file vertex id of every pickable vertex; ``points``: position of every such vertex).

Every viewer is drawn by one three.js WebGL renderer (vendored in ``static/``) in
scissored viewports, so the page is not limited by the browser's ~16 live WebGL contexts.
Meshes over ``max_faces`` faces are shown decimated by vertex clustering (picking and
markers still use the full mesh's vertices).
"""

from __future__ import annotations

import base64
import functools
import http.server
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..evaluation.datasets import read_seg
from ..geometry.sampling import farthest_point_sample
from ..log import get_logger
from ..workflow.stored import StoredNetwork
from . import render as R
from .explore import _store
from .export import _read_coseg, shape_colours

__all__ = ["MAX_FACES", "build_view", "decimate", "descriptor_layout", "make_server",
           "page_url", "serve", "spread_shapes"]

log = get_logger("fmapflow.view")

#: Faces a viewer shows at most (bigger meshes are decimated for display only).
MAX_FACES = 20_000
STATIC = Path(__file__).with_name("static")
_GREY = np.array([0.72, 0.74, 0.78])


# -- layout and choice of shapes --------------------------------------------------------------
def descriptor_layout(D) -> tuple[np.ndarray, np.ndarray]:
    """First two principal components of descriptors ``D`` (N, d): ((N, 2) coordinates,
    (2,) fractions of the variance they explain); zero columns where N is too small."""
    X = np.asarray(D, dtype=float)
    X = X - X.mean(axis=0)
    out, frac = np.zeros((len(X), 2)), np.zeros(2)
    if len(X) < 2 or not np.any(X):
        return out, frac
    U, S, _ = np.linalg.svd(X, full_matrices=False)
    k = min(2, len(S))
    out[:, :k] = U[:, :k] * S[:k]
    frac[:k] = S[:k] ** 2 / np.sum(S ** 2)
    return out, frac


def spread_shapes(ids: list[str], D, k: int, first: str | None = None) -> list[str]:
    """``k`` ids spread over the collection: farthest-point samples of the standardized
    descriptors (all ids, in order, when there are at most ``k``), ``first`` first."""
    ids = [str(s) for s in ids]
    start = ids.index(str(first)) if first is not None else 0
    if len(ids) <= k:
        return [ids[start], *[s for s in ids if s != ids[start]]]
    X = np.asarray(D, dtype=float)
    X = (X - X.mean(axis=0)) / np.maximum(X.std(axis=0), 1e-12)
    return [ids[int(i)] for i in farthest_point_sample(X, k, start=start)]


# -- meshes -----------------------------------------------------------------------------------
def _cluster(V: np.ndarray, F: np.ndarray, cells: int):
    lo = V.min(axis=0)
    size = max(float(np.ptp(V, axis=0).max()), 1e-12) / cells
    key = np.floor((V - lo) / size).astype(np.int64)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    G = inv.ravel()[F]
    ok = (G[:, 0] != G[:, 1]) & (G[:, 1] != G[:, 2]) & (G[:, 0] != G[:, 2])
    _, first = np.unique(np.sort(G[ok], axis=1), axis=0, return_index=True)
    return inv.ravel(), np.flatnonzero(ok)[np.sort(first)]


def decimate(vertices, faces, max_faces: int = MAX_FACES):
    """A mesh of at most ``max_faces`` faces for display, by vertex clustering on a grid
    (as fine as the budget allows; a cluster sits at the mean of its vertices).

    Returns ``(V, F, vertex_cluster, kept_faces)``: the new mesh, the new vertex of every
    old vertex and the old face of every new face (the mesh itself when it is small).
    """
    V, F = np.asarray(vertices, dtype=float), np.asarray(faces, dtype=np.int64)
    if len(F) <= max_faces:
        return V, F, np.arange(len(V)), np.arange(len(F))
    lo, hi, best = 2, 4096, None
    while lo <= hi:  # the finest grid whose mesh fits the budget
        mid = (lo + hi) // 2
        inv, kept = _cluster(V, F, mid)
        if len(kept) <= max_faces:
            best, lo = (inv, kept), mid + 1
        else:
            hi = mid - 1
    inv, kept = best if best is not None else _cluster(V, F, 2)
    n = int(inv.max()) + 1
    count = np.bincount(inv, minlength=n)[:, None]
    W = np.stack([np.bincount(inv, weights=V[:, c], minlength=n) for c in range(3)], 1)
    return W / count, inv[F[kept]], inv, kept


def _b64(a, dtype) -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype=dtype).tobytes()).decode("ascii")


def _rgb8(c) -> np.ndarray:
    c = np.asarray(c, dtype=float)
    c = np.where(np.isfinite(c), c, _GREY)
    return np.round(np.clip(c, 0.0, 1.0) * 255).astype(np.uint8)


def _hex(rgb) -> str:
    return "#" + "".join(f"{int(v):02x}" for v in _rgb8(np.asarray(rgb)[None])[0])


def _face_labels(st: StoredNetwork, shape, folder: Path) -> np.ndarray | None:
    """Co-segmentation label of every cleaned face of ``shape`` (None: no ``<id>.seg``)."""
    path = folder / f"{shape.id}.seg"
    if not path.is_file():
        return None
    lab = read_seg(path, n_faces=len(st.mesh_file(shape.id).faces))
    src = shape.source_face_ids
    return lab if src is None else lab[np.asarray(src, dtype=np.int64)]


# -- the page ---------------------------------------------------------------------------------
def _shape_doc(st, shape, *, colours, labels, palette, pickable, max_faces, seed):
    sid = shape.id
    V, F = np.asarray(shape.vertices, dtype=float), np.asarray(shape.faces, dtype=np.int64)
    vid = np.asarray(st.vertex_ids(sid), dtype=np.int64)
    Vd, Fd, inv, kept = decimate(V, F, max_faces)
    doc: dict[str, Any] = {"id": sid, "group": st.group_of(sid), "n_vertices": len(V),
                           "n_faces": len(F), "shown_faces": len(Fd)}
    if labels is not None:
        lab = labels[kept]
        pal = np.vstack([palette, _GREY])
        doc.update(colour_on="face", labels=_b64(lab, np.int32),
                   colours=_b64(_rgb8(pal[np.where(lab >= 0, lab, len(pal) - 1)]), np.uint8))
    else:
        col = colours[vid] if colours is not None else np.tile(_GREY, (len(V), 1))
        col = np.where(np.isfinite(col), col, _GREY)
        n = len(Vd)
        mean = np.stack([np.bincount(inv, weights=col[:, c], minlength=n) for c in range(3)],
                        1) / np.bincount(inv, minlength=n)[:, None]
        doc.update(colour_on="vertex", colours=_b64(_rgb8(mean), np.uint8))
    doc.update(vertices=_b64(Vd, np.float32), faces=_b64(Fd, np.uint32))
    rows = farthest_point_sample(V, min(int(pickable), len(V)), seed=seed, start=0)
    doc["pick"] = [int(v) for v in vid[rows]]
    return doc, V, vid


def _points(V: np.ndarray, vid: np.ndarray, file_ids) -> dict[str, list[float]]:
    row = np.full(int(vid.max()) + 1, -1, dtype=np.int64)
    row[vid] = np.arange(len(vid))
    ids = np.unique(np.asarray(file_ids, dtype=np.int64))
    return {str(int(v)): [round(float(x), 6) for x in V[row[v]]] for v in ids}


def build_view(store, out, *, coseg=None, template: str | None = None, max_shapes: int = 24,
               pickable: int = 300, max_faces: int = MAX_FACES, seed: int = 0,
               conversion: str = "guided") -> dict:
    """Write ``out/index.html`` (the page, module docstring) and ``out/view.json`` (what it
    shows); returns that dict.

    Parameters
    ----------
    store : path, RunStore or StoredNetwork
        A finished run.
    out : path
        Output folder.
    coseg : path, optional
        A ``fmapflow coseg --out`` folder: colour the shapes by its labels.
    template : str, optional
        The shape whose colour field is carried (default: the first shape); always shown.
    max_shapes : int
        Viewers at most; spread shapes are chosen when the network has more.
    pickable : int
        Farthest-point vertices per shown shape whose images are precomputed.
    max_faces : int
        Faces a viewer draws at most (larger meshes are decimated for display).
    seed : int
        Seed of the shape and vertex choices.
    conversion : str
        Point-map conversion of the images (:mod:`fmapflow.workflow.conversion`): the
        default "guided" costs ~0.02 s per pair, "parts" (``fmapflow transfer``'s
        default for rigid runs) ~0.3 s, too slow for the 552 pairs of 24 viewers.
    """
    t0 = time.perf_counter()
    st = _store(store)
    if max_shapes < 1 or pickable < 1 or max_faces < 4:
        raise InputError("--max-shapes and the pickable vertices must be at least 1 "
                         "(and the face budget at least 4)")
    net_ids = [str(s) for s in st.network.shape_ids]
    template = net_ids[0] if template is None else str(template)
    st.locate(template)
    if template not in net_ids:
        raise InputError(f"--template {template!r} is not in the network")
    all_ids = st.ids
    D = st.descriptors
    row = {s: k for k, s in enumerate(all_ids)}
    shown = spread_shapes(net_ids, D[[row[s] for s in net_ids]], max_shapes, first=template)
    xy, frac = descriptor_layout(D)
    group = {s: g for g, mem in enumerate(st.level1_groups) for s in mem}
    n_groups = len(st.level1_groups)

    cdir = None if coseg is None else Path(coseg)
    cdoc = {} if cdir is None else _read_coseg(cdir)
    colours = None if cdir is not None else shape_colours(st, template, shown)
    loaded = {sid: st.mesh(sid, check=True) for sid in shown}
    labels: dict[str, np.ndarray | None] = {sid: None for sid in shown}
    n_parts = int(cdoc.get("n_parts", 0))
    if cdir is not None:
        labels = {sid: _face_labels(st, loaded[sid], cdir) for sid in shown}
        missing = [s for s in shown if labels[s] is None]
        if missing:
            log.warning("view: no co-segmentation for %d shown shapes (%s) in %s: grey",
                        len(missing), ", ".join(missing[:5]), cdir)
        n_parts = max([n_parts, *[int(v.max()) + 1 for v in labels.values()
                                  if v is not None and v.size]])
        labels = {s: np.full(loaded[s].n_faces, -1, dtype=np.int64) if v is None else v
                  for s, v in labels.items()}
    palette = R.label_palette(n_parts)
    shapes, meshes = [], {}
    for sid in shown:
        doc, V, vid = _shape_doc(st, loaded[sid], labels=labels[sid], palette=palette,
                                 colours=None if colours is None else colours[sid],
                                 pickable=pickable, max_faces=max_faces, seed=seed)
        shapes.append(doc)
        meshes[sid] = (V, vid)
    log.info("view: images of the pickable vertices of %d shapes (%d transfers)",
             len(shapes), len(shapes) * (len(shapes) - 1))
    for s_doc in shapes:  # the images of every pickable vertex on every other shown shape
        s_doc["images"] = {}
        for t_doc in shapes:
            t = t_doc["id"]
            img = (s_doc["pick"] if t == s_doc["id"] else
                   [int(v) for v in st.transfer(s_doc["id"], t, s_doc["pick"],
                                                conversion=conversion)])
            s_doc["images"][t] = img
    for t_doc in shapes:
        needed = [v for s_doc in shapes for v in s_doc["images"][t_doc["id"]]]
        t_doc["points"] = _points(*meshes[t_doc["id"]], needed)

    names = {str(k): str(v) for k, v in (cdoc.get("part_names") or {}).items()}
    data = {
        "store": str(st.path), "template": template,
        "colouring": "coseg" if cdir is not None else "colour_field",
        "n_shapes": len(all_ids), "n_network": len(net_ids),
        "layout": {"ids": all_ids, "x": [float(v) for v in xy[:, 0]],
                   "y": [float(v) for v in xy[:, 1]],
                   "group": [int(group.get(s, -1)) for s in all_ids],
                   "in_network": [s in set(net_ids) for s in all_ids],
                   "explained": [float(v) for v in frac]},
        "group_colours": [_hex(c) for c in R.label_palette(n_groups)],
        "parts": ([{"label": k, "name": names.get(str(k), f"part {k}"),
                    "colour": _hex(palette[k])} for k in range(n_parts)]
                  if cdir is not None else []),
        "shapes": shapes,
    }
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    page = out / "index.html"
    tmp = page.with_name(page.name + ".part")
    tmp.write_text(_html(data), encoding="utf-8")
    tmp.replace(page)
    summary = {"page": str(page), "store": str(st.path), "template": template,
               "colouring": data["colouring"], "coseg": None if cdir is None else str(cdir),
               "shown": shown, "n_shapes": len(all_ids), "pickable": pickable,
               "max_faces": max_faces, "bytes": page.stat().st_size,
               "seconds": round(time.perf_counter() - t0, 2)}
    (out / "view.json").write_text(json.dumps(summary, indent=2))
    log.info("view: %d of %d shapes, %s, %.1f MB in %s (%.1f s)", len(shown), len(all_ids),
             data["colouring"].replace("_", " "), summary["bytes"] / 1e6, page,
             summary["seconds"])
    return summary


def _html(data: dict) -> str:
    js = (STATIC / "view.js").read_text(encoding="utf-8")
    css = (STATIC / "view.css").read_text(encoding="utf-8")
    three = (STATIC / "three.view.min.js").read_text(encoding="utf-8")
    payload = json.dumps(data, separators=(",", ":")).replace("</", "<\\/")
    title = f"fmapflow view: {Path(data['store']).name}"
    return (
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
        f"<title>{_escape(title)}</title>\n<style>\n{css}\n</style>\n</head>\n<body>\n"
        "<canvas id=\"gl\"></canvas>\n<main id=\"content\"></main>\n"
        f"<script id=\"fmapflow-data\" type=\"application/json\">{payload}</script>\n"
        f"<script>\n{three}\n</script>\n<script>\n{js}\n</script>\n</body>\n</html>\n")


def _escape(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


# -- serving ----------------------------------------------------------------------------------
def make_server(out, *, port: int = 0, host: str = "127.0.0.1"):
    """An HTTP server of the folder ``out`` on ``host`` (loopback by default; ``port`` 0
    picks a free one), not yet serving: ``serve_forever()`` / ``shutdown()`` it."""
    folder = Path(out)
    if not (folder / "index.html").is_file():
        raise InputError(f"{folder}: no index.html (fmapflow view --out writes it)")
    handler = functools.partial(_QuietHandler, directory=str(folder))
    return http.server.ThreadingHTTPServer((host, int(port)), handler)


def page_url(server) -> str:
    """The URL of the page a :func:`make_server` server serves."""
    host, port = server.server_address[:2]
    return f"http://{host}:{port}/index.html"


def serve(out, *, port: int = 0, host: str = "127.0.0.1", announce=print) -> None:
    """Serve the folder ``out`` (:func:`make_server`) until interrupted; ``announce`` gets
    the page's URL first."""
    with make_server(out, port=port, host=host) as httpd:
        announce(page_url(httpd))
        try:
            httpd.serve_forever()
        except KeyboardInterrupt:
            pass


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, format, *args):  # the base class's signature
        log.debug("view server: " + format, *args)
