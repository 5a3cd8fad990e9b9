"""Co-segmenting a finished run (paper section 5.1): the I/O edge of :mod:`fmapflow.apps.coseg`.

Reads a run store (:class:`fmapflow.workflow.stored.StoredNetwork`), builds for every shape of
the unified network the inputs of
:func:`fmapflow.apps.coseg.cosegment`, runs it, and writes

* ``DIR/<id>.seg``: one integer label per face of the shape's *file* (file face order, the
  format of :func:`fmapflow.evaluation.datasets.read_seg`); label g is group g of
  ``coseg.json``, the same part on every shape.  Faces removed by cleaning (zero area)
  get -1 (and so does every face of a shape that contains no group).
* ``DIR/coseg.json``: the groups (latent function indices), the groups present on each
  shape, per-shape label counts (file faces), energies and timings.
* ``DIR/coseg.png``: a gallery of up to :data:`GALLERY_SHAPES` shapes coloured by label.

Face indicator coefficients.  The store keeps each shape's basis ``Phi`` at the vertices of
the cleaned mesh (see :mod:`fmapflow.apps.explore`).  The indicator of face p is, as in
:func:`fmapflow.apps.explore.load_region`, the fraction of the lumped area ``a_v`` around
each vertex that lies in p: ``u_v = (|p| / 3) / a_v`` at p's three corners, 0 elsewhere.  Its
area-weighted least-squares fit is

    g_p = (Phi^T A Phi)^+ Phi^T A u = (|p| / 3) (Phi^T A Phi)^+ (Phi_a + Phi_b + Phi_c),

i.e. the mean of the three corner rows times the inverse Gram matrix (the identity for a
mass-orthonormal mesh basis), up to a scale that :func:`cosegment` normalizes away.  All
faces at once: one (F, K) x (K, K) product.

``shapes=N`` limits the MRFs to the first N shapes of the network (for speed): the groups
of (14) and the part prototypes still come from the whole network (the face coefficients
of every shape are read), so the labels of the N shapes are those a full run gives.

Method (see :func:`fmapflow.apps.coseg.cosegment`): ``"refined"`` (default) splits the
consistent latent span into parts by joint clustering of the heat-smoothed face
indicators of all shapes in the latent space, merges intrinsically identical clusters
(repeated instances), and solves (15) with area-weighted unaries and length-weighted (17);
``"subspaces"`` is the paper's 5.1 as written (labels = the groups of (14)).

Refined runs.  A network refined beyond the run's ``basis_size`` (Consistent ZoomOut) is
co-segmented at ``basis_size`` (:func:`coseg_network`,
:attr:`fmapflow.workflow.stored.StoredNetwork.basis_network`): a single-level run through
its own solution before the refinement, a deeper one through the refined network's
coarse latent functions (:meth:`fmapflow.network.MapNetwork.coarse`).  The refined
network's other latent functions live in high frequencies, and read through them the face
indicators of man-made shapes cluster less by part (COSEG chairs refined, accuracy through
the coarse functions / through all: upright 0.955 / 0.28, rigid 0.918 / 0.381, spectral
0.718 / 0.528; unrefined upright 0.975; benchmarks/README.md).
``latent="all"`` (``fmapflow coseg --latent all``) reads them all.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib import colormaps

from ..errors import InputError
from ..evaluation.datasets import read_seg
from ..log import get_logger
from ..network import MapNetwork
from ..workflow.store import jsonable
from ..workflow.stored import StoredNetwork
from . import render as R
from .coseg import cosegment, face_adjacency
from .explore import _store, application_network
from .part_names import TABLE_FILE, read_label_table, vote_part_names

__all__ = ["GALLERY_SHAPES", "coseg_network", "shape_coseg_inputs", "cosegment_run",
           "write_cosegmentation", "render_labels"]

GALLERY_SHAPES = 12


def coseg_network(st: StoredNetwork, latent: str = "coarse") -> MapNetwork:
    """The network a run is co-segmented with: the stored one, or for a refined run
    (``latent="coarse"``) the network at the run's ``basis_size``; ``"all"``: the refined
    network as stored
    (:func:`fmapflow.apps.explore.application_network`)."""
    return application_network(st, latent)


def shape_coseg_inputs(st: StoredNetwork, shape_id: str, *,
                       size: int | None = None) -> dict[str, Any]:
    """Inputs of :func:`cosegment` for one shape of a run, from its stored basis and mesh.

    ``size``: the first ``size`` eigenfunctions of the stored basis only (the basis size of
    :func:`coseg_network`); default all.

    Returns
    -------
    dict
        ``coeffs`` (F, K) face indicator coefficients, ``edges`` (E, 2), ``weights`` (E,)
        and ``lengths`` (E,) from :func:`fmapflow.apps.coseg.face_adjacency`, face
        ``areas`` (F,), the basis eigenvalues ``evals`` (K,), the cleaned mesh
        ``vertices`` / ``faces``, ``source_face_ids`` (or None) and ``n_file_faces``.
    """
    basis = st.basis(shape_id)
    shape = st.mesh(shape_id, check=True)
    V, F = np.asarray(shape.vertices), np.asarray(shape.faces)
    Phi = basis.evecs if size is None else basis.evecs[:, :int(size)]
    fa = np.asarray(shape.face_areas, dtype=float)
    a = shape.vertex_areas
    gram = Phi.T @ (a[:, None] * Phi)
    corner_mean = Phi[F].mean(axis=1)  # (F, K)
    coeffs = corner_mean @ np.linalg.pinv(gram, rcond=1e-10, hermitian=True)
    edges, weights, lengths = face_adjacency(V, F, return_lengths=True)
    if shape.source_face_ids is None:
        n_file = shape.n_faces
    else:  # the loaded triangle list, trailing removed faces included
        n_file = int(len(st.mesh_file(shape_id).faces))
    return {"coeffs": coeffs, "edges": edges, "weights": weights, "lengths": lengths,
            "areas": fa, "evals": np.asarray(basis.evals, dtype=float)[:Phi.shape[1]],
            "vertices": V,
            "faces": F, "source_face_ids": shape.source_face_ids, "n_file_faces": n_file}


def _file_labels(labels: np.ndarray, inp: dict) -> np.ndarray:
    """Labels of the cleaned faces -> one label per file face (-1 for removed faces).

    The inverse direction of :meth:`fmapflow.geometry.Shape.map_face_values`."""
    src = inp["source_face_ids"]
    if src is None:
        return np.asarray(labels, dtype=np.int64)
    out = np.full(int(inp["n_file_faces"]), -1, dtype=np.int64)
    out[np.asarray(src, dtype=np.int64)] = labels
    return out


def truth_part_names(st: StoredNetwork, ids, labels, inputs) -> dict[int, str]:
    """Names of the found parts from a collection's ground truth, where it has one.

    For shapes ``DIR/shapes/<id>.*`` with a label table ``DIR/labels.json`` and ground-truth
    labels ``DIR/labels/<id>.seg`` (a generated collection), part k is named by the
    area-weighted majority of the ground-truth names over its faces
    (:func:`fmapflow.apps.part_names.vote_part_names`).  ``labels``: the found labels of
    the cleaned faces of each shape of ``ids``; ``inputs``: their
    :func:`shape_coseg_inputs`.  Returns ``{}`` when no shape has both (nothing named);
    an unreadable table or truth file is logged and skipped.
    """
    log = get_logger("apps.coseg")
    tables: dict[Path, dict[int, str] | None] = {}
    parts, truth, areas = [], [], []
    names: dict[str, int] = {}  # every root's names, numbered: roots may have own tables
    unnamed = 2**40  # a ground-truth label missing from its table
    for sid, lab in zip(ids, labels, strict=True):
        path = st.shape_path(sid)
        if not isinstance(path, Path):  # a URL: label tables are read from local folders
            continue
        root = path.parent.parent
        if root not in tables:
            tables[root] = None
            if (root / TABLE_FILE).is_file():
                try:
                    tables[root] = read_label_table(root / TABLE_FILE)
                except InputError as exc:
                    log.warning("part names: %s", exc)
        seg = root / "labels" / f"{sid}.seg"
        if tables[root] is None or not seg.is_file():
            continue
        inp = inputs[sid]
        try:
            gt = read_seg(seg, n_faces=int(inp["n_file_faces"]))
        except InputError as exc:
            log.warning("part names: %s", exc)
            continue
        src = inp["source_face_ids"]
        if src is not None:
            gt = gt[np.asarray(src, dtype=np.int64)]
        code = {k: names.setdefault(v, len(names)) for k, v in tables[root].items()}
        parts.append(lab)
        u, inv = np.unique(gt, return_inverse=True)
        coded = np.array([code.get(t, unnamed) if t >= 0 else -1 for t in u.tolist()],
                         dtype=np.int64)
        truth.append(coded[inv.ravel()])
        areas.append(inp["areas"])
    if not parts:
        return {}
    return vote_part_names(parts, truth, areas, {v: k for k, v in names.items()})


def cosegment_run(store, *, threshold: float = 0.9, smoothness: float = 1.0,
                  shapes: int | None = None, backend: str = "auto", method: str = "refined",
                  latent: str = "coarse", **options) -> dict[str, Any]:
    """Co-segment the shapes of a finished run (module docstring).

    Parameters
    ----------
    store : path or RunStore
    threshold, smoothness, backend, method
        See :func:`fmapflow.apps.coseg.cosegment`.
    shapes : int, optional
        Solve the MRFs of the first N shapes only (the parts still come from all shapes).
    latent : {"coarse", "all"}
        For a refined run: the latent functions of its ``basis_size`` (default), or all of
        the refined network's (:func:`coseg_network`; no difference for unrefined runs).
    **options
        Further keyword options of :func:`~fmapflow.apps.coseg.cosegment` (``heat``,
        ``max_parts``, ``n_parts``, ``merge_effect``, ``seed``, ...).

    Returns
    -------
    dict
        ``ids`` (the shapes segmented), ``result`` (the :class:`CosegResult`, rows of the
        segmented shapes only), ``inputs`` ({id: shape_coseg_inputs}), ``file_labels``
        ({id: int array, one per file face}), ``all_ids`` (every shape of the network),
        ``part_names`` ({part: name} from the collection's ground truth, see
        :func:`truth_part_names`; ``{}`` without one), ``latent`` (the network read:
        ``view``, ``basis_size``, ``latent_dim``) and ``seconds``.
    """
    if shapes is not None and (isinstance(shapes, bool) or int(shapes) < 1):
        raise InputError(f"shapes must be a positive integer, got {shapes!r}")
    t0 = time.perf_counter()
    st = _store(store)
    if "shapes" not in st.meta:
        raise InputError(f"{st.path}: the run has not got past the scan; rerun it")
    net = coseg_network(st, latent)
    all_ids = [str(s) for s in net.shape_ids]
    n_use = len(all_ids) if shapes is None else min(int(shapes), len(all_ids))
    ids = all_ids[:n_use]
    t1 = time.perf_counter()
    # every shape's face coefficients take part in the parts (all methods see the whole
    # network); the MRFs are solved for the first n_use shapes only
    inputs = {sid: shape_coseg_inputs(st, sid, size=net.K) for sid in all_ids}
    t2 = time.perf_counter()
    seq = [inputs[sid] for sid in all_ids]
    try:
        res = cosegment(
            net, [d["coeffs"] for d in seq], [d["edges"] for d in seq],
            [d["weights"] for d in seq], method=method, threshold=threshold,
            smoothness=smoothness, backend=backend, evals=[d["evals"] for d in seq],
            face_areas=[d["areas"] for d in seq], edge_lengths=[d["lengths"] for d in seq],
            mrf_shapes=range(n_use), **options)
    except ValueError as exc:
        raise InputError(f"co-segmentation failed: {exc}") from None
    t3 = time.perf_counter()
    file_labels = {sid: _file_labels(res.labels[s], inputs[sid]) for s, sid in enumerate(ids)}
    part_names = truth_part_names(st, ids, [res.labels[s] for s in range(len(ids))], inputs)
    return {
        "ids": ids, "all_ids": all_ids, "result": res,
        "inputs": {sid: inputs[sid] for sid in ids}, "file_labels": file_labels,
        "part_names": part_names,
        "latent": {"view": latent, "basis_size": int(net.K), "latent_dim": int(net.latent_dim)},
        "seconds": {"open": t1 - t0, "inputs": t2 - t1, "cosegment": t3 - t2,
                    "names": time.perf_counter() - t3},
    }


def _palette(n: int) -> np.ndarray:
    cmap = colormaps["tab10" if n <= 10 else "tab20"]
    return np.array([cmap(k % cmap.N)[:3] for k in range(max(n, 1))])


def render_labels(meshes, labels, titles, path, *, n_labels: int, ncols: int | None = None,
                  suptitle: str | None = None, panel: float = 2.6, dpi: int = 100,
                  max_faces: int | None = None, seed: int = 0, names=None) -> Path:
    """A gallery of meshes with every face coloured by its label (-1: grey), with a legend.

    Like :func:`fmapflow.apps.render.render_gallery` (same view and shading), with a
    categorical palette instead of one highlight colour.  Every face is drawn up to
    ``max_faces`` per mesh (default :data:`fmapflow.apps.render.FULL_FACES`); a larger mesh
    is drawn from a per-part subsample that keeps every part
    (:func:`~fmapflow.apps.render.subsample_parts`).  The legend names the labels shown by
    ``names`` (``{label: name}``, int or str keys, as ``coseg.json``'s ``part_names``;
    ``part k`` for the others)."""
    fig = R.label_figure(meshes, labels, titles, n_labels=n_labels, names=names, ncols=ncols,
                         suptitle=suptitle, panel=panel, dpi=dpi, seed=seed,
                         max_faces=R.FULL_FACES if max_faces is None else max_faces)
    return R._save(fig, path)


def write_cosegmentation(store, *, out, threshold: float = 0.9, smoothness: float = 1.0,
                         shapes: int | None = None, plot: bool = True,
                         backend: str = "auto", method: str = "refined",
                         latent: str = "coarse", **options) -> dict[str, Any]:
    """:func:`cosegment_run`, then ``out/<id>.seg``, ``out/coseg.json`` and (``plot``)
    ``out/coseg.png``.  Returns the JSON written.

    JSON keys: ``groups`` / ``n_groups`` (the subspaces of (14)), ``parts`` / ``n_parts``
    (label k's prototypes, or ``[k]`` = group k for ``method="subspaces"``),
    ``part_names`` (only for a collection with a label table and ground-truth labels beside
    its shapes: ``{"k": name}``, :func:`truth_part_names`), ``presence`` (labels present
    on each segmented shape), ``label_counts`` (file faces per label), ``energies``,
    ``clustering`` (silhouettes, merge effects), ``latent`` (the network read, see
    :func:`cosegment_run`), ``seconds``."""
    run = cosegment_run(store, threshold=threshold, smoothness=smoothness, shapes=shapes,
                        backend=backend, method=method, latent=latent, **options)
    res, ids = run["result"], run["ids"]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    for sid in ids:
        lab = run["file_labels"][sid]
        (out / f"{sid}.seg").write_text("".join(f"{int(v)}\n" for v in lab))
    G = res.n_parts
    counts = {}
    for sid in ids:
        v, c = np.unique(run["file_labels"][sid], return_counts=True)
        counts[sid] = {str(int(a)): int(b) for a, b in zip(v, c, strict=True)}
    doc: dict[str, Any] = {
        "store": str(_store(store).path), "threshold": float(threshold),
        "smoothness": float(smoothness), "method": method, "latent": run["latent"],
        "options": {k: v for k, v in options.items() if isinstance(v, (int, float, str))},
        "n_shapes": len(run["all_ids"]),
        "segmented": ids,
        "groups": [[int(x) for x in g] for g in res.groups],
        "n_groups": len(res.groups),
        "parts": [[int(x) for x in g] for g in res.parts],
        "n_parts": G,
        **({"part_names": {str(k): v for k, v in run["part_names"].items()}}
           if run["part_names"] else {}),
        "presence": {sid: [int(g) for g in np.flatnonzero(res.presence[s])]
                     for s, sid in enumerate(ids)},
        "clustering": jsonable(res.info),
        "label_counts": counts,
        "energies": {sid: float(res.energies[s]) for s, sid in enumerate(ids)},
        "seg_files": [str(out / f"{sid}.seg") for sid in ids],
        "seconds": dict(run["seconds"]),
    }
    doc["seconds"]["write"] = time.perf_counter() - t0
    if plot:
        t1 = time.perf_counter()
        shown = ids[:GALLERY_SHAPES]
        inp = run["inputs"]
        cleaned = [res.labels[ids.index(sid)] for sid in shown]
        render_labels(
            [(inp[sid]["vertices"], inp[sid]["faces"]) for sid in shown], cleaned,
            [f"{sid}  ({len(np.unique(lab[lab >= 0]))} parts)"
             for sid, lab in zip(shown, cleaned, strict=True)],
            out / "coseg.png", n_labels=G, names=run["part_names"] or None,
            suptitle=f"co-segmentation: {G} parts over {len(run['all_ids'])} shapes "
                     f"({method}, threshold {threshold:g}, smoothness {smoothness:g})",
        )
        doc["figure"] = str(out / "coseg.png")
        doc["seconds"]["render"] = time.perf_counter() - t1
    (out / "coseg.json").write_text(json.dumps(doc, indent=2))
    return doc
