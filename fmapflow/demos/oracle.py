"""The oracle demo: the single-level algorithm alone, in one process, on generated chairs.

Meshes -> bases -> samples -> the generator's true correspondences with planted outliers
-> (7) -> (8) -> map network, scored against the ground truth (``fmapflow demo --oracle``):
what the network does with a known noise level, without a pairwise matcher.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import Config
from ..evaluation.metrics import kim_curve
from ..evaluation.plots import plot_kim_curves
from ..geometry import Basis, Shape, compute_basis, load_collection, sample_vertices
from ..log import get_logger
from ..maps.correspondence import least_squares_map
from ..maps.functional import point_correspondences
from ..maps.pointmap import fmap_to_pointmap
from ..network.data import PairCorrespondences
from ..network.mapnet import MapNetwork
from ..network.solve import solve_single_level
from ..synth.chairs import true_correspondence
from ..synth.collection import load_truth, write_collection

__all__ = ["ShapeData", "prepare_shapes", "run_demo"]

log = get_logger("fmapflow.demos.oracle")


@dataclass(frozen=True)
class ShapeData:
    """Per-shape data of the pipeline: the mesh, its reduced functional space, its samples."""

    shape: Shape
    basis: Basis
    samples: np.ndarray  # (m,) vertex ids


def prepare_shapes(
    shapes: list[Shape], *, basis_size: int = Config.basis_size,
    samples: int = Config.samples, seed: int = 0
) -> list[ShapeData]:
    """Compute the basis (paper 2.1) and the farthest-point samples of every shape."""
    out = []
    for k, s in enumerate(shapes):
        t0 = time.perf_counter()
        b = compute_basis(s, k=basis_size, seed=seed)
        smp = sample_vertices(s, samples, seed=seed)
        out.append(ShapeData(shape=s, basis=b, samples=smp))
        log.info(
            "[%d/%d] %s: %d vertices, %s basis K=%d, %.2f s", k + 1, len(shapes), s.id,
            s.n_vertices, b.kind, b.K, time.perf_counter() - t0,
        )
    return out


def _vertex_errors(pred, true, target: Shape) -> np.ndarray:
    """Euclidean error between predicted and true image vertices / sqrt(area)."""
    v = target.vertices
    return np.linalg.norm(v[pred] - v[true], axis=1) / np.sqrt(target.area)


def _oracle_correspondences(data, truths, outlier_fraction: float, rng):
    """(pairs, PairCorrespondences with outliers, clean (C, D) per pair) of every ordered
    pair: the generator's true images of the samples, a fraction replaced by random
    vertices."""
    N = len(data)
    pairs, Cs, Ds, clean = [], [], [], []
    for i in range(N):
        for j in range(N):
            if i == j:
                continue
            src_v = data[i].samples
            img = true_correspondence(truths[i], truths[j], vertices=src_v)
            clean.append(point_correspondences(data[i].basis, data[j].basis, src_v, img))
            n_out = int(round(outlier_fraction * src_v.size))
            bad = rng.choice(src_v.size, n_out, replace=False)
            img = img.copy()
            img[bad] = rng.integers(0, data[j].shape.n_vertices, n_out)
            C, D = point_correspondences(data[i].basis, data[j].basis, src_v, img)
            pairs.append((i, j))
            Cs.append(C)
            Ds.append(D)
    corr = PairCorrespondences.from_arrays(
        np.array(pairs), Cs, Ds, basis_sizes=np.array([d.basis.K for d in data]),
        source="demo",
    )
    return pairs, corr, clean


def _score(data, truths, pairs, corr, clean, X, net, rng, *, eval_pairs: int,
           eval_vertices: int) -> tuple[dict[str, list], int]:
    """Errors of each method's maps on held-out vertices of random ordered pairs."""
    names = ["pairwise (1), no outliers", "pairwise (1)", "low-rank (7)", "network (7)+(8)"]
    errs: dict[str, list] = {name: [] for name in names}
    n_no_image = 0
    K = corr.K
    pick = rng.choice(len(pairs), min(eval_pairs, len(pairs)), replace=False)
    for p in pick:
        i, j = pairs[p]
        si, sj = data[i].shape, data[j].shape
        true = true_correspondence(truths[i], truths[j])
        verts = rng.choice(si.n_vertices, min(eval_vertices, si.n_vertices), replace=False)
        has = true[verts] >= 0
        n_no_image += int((~has).sum())
        verts = verts[has]
        Ki, Kj = corr.basis_sizes[i], corr.basis_sizes[j]
        ev_i = data[i].basis.evecs[: si.n_vertices]
        ev_j = data[j].basis.evecs[: sj.n_vertices]
        maps = {
            "pairwise (1), no outliers": least_squares_map(*clean[p]),
            "pairwise (1)": least_squares_map(corr.C[p, :Ki], corr.D[p, :Kj]),
            "low-rank (7)": X[j * K : j * K + Kj, i * K : i * K + Ki],
            "network (7)+(8)": net.map(i, j),
        }
        for name, Xij in maps.items():
            pred = fmap_to_pointmap(Xij, ev_i[verts], ev_j, method="nn")
            errs[name].append(_vertex_errors(pred, true[verts], sj))
    return errs, n_no_image


def run_demo(
    out: str | Path,
    *,
    count: int = 20,
    seed: int = 0,
    outlier_fraction: float = 0.2,
    basis_size: int = Config.basis_size,
    samples: int = Config.samples,
    eval_pairs: int = 60,
    eval_vertices: int = 400,
) -> dict:
    """The embedded main job: generated chairs, oracle correspondences with outliers, (7)+(8).

    The correspondences are the generator's ground truth at the 60 samples with a fraction
    replaced by random points (outliers) — a stand-in for a pairwise matcher, so that the
    demo measures what the network does with a known noise level.  Results are scored
    against the ground truth on vertices not used as samples.

    Returns
    -------
    dict
        The summary also written to ``out/summary.json``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    coll_dir = out / "collection"
    t_start = time.perf_counter()
    write_collection(coll_dir, family="chairs", count=count, seed=seed)
    coll = load_collection(coll_dir / "shapes")
    for sid, path, reason in coll.failures:
        log.warning("set aside %s (%s): %s", sid, path, reason)
    shapes = coll.shapes
    truths = [load_truth(coll_dir / "truth" / f"{s.id}.npz") for s in shapes]
    data = prepare_shapes(shapes, basis_size=basis_size, samples=samples, seed=seed)
    N = len(data)
    rng = np.random.default_rng(seed)

    t_corr = time.perf_counter()
    pairs, corr, clean = _oracle_correspondences(data, truths, outlier_fraction, rng)
    log.info(
        "correspondences: %d ordered pairs in %.1f s", len(pairs), time.perf_counter() - t_corr
    )

    res = solve_single_level(corr)
    rec, lat = res.recovery, res.latent
    t_rec, t_ext = res.report["recovery_seconds"], res.report["extraction_seconds"]
    net = MapNetwork(
        Y=lat.Y, Y_pinv=lat.Y_pinv, basis_sizes=corr.basis_sizes,
        shape_ids=[s.id for s in shapes], meta={"source": "fmapflow demo"},
    )
    net.save(out / "network.npz")
    log.info(
        "recovery %.2f s (%d it), extraction %.2f s (latent dimension %d)",
        t_rec, rec.iterations, t_ext, lat.latent_dim,
    )

    errs, n_no_image = _score(data, truths, pairs, corr, clean, rec.X, net, rng,
                              eval_pairs=eval_pairs, eval_vertices=eval_vertices)
    thresholds = np.linspace(0, 0.25, 26)
    curves, table = {}, {}
    for name, e in errs.items():
        e = np.concatenate(e)
        frac = kim_curve(e, thresholds)
        curves[name] = (thresholds, frac)
        table[name] = {
            "within_0.05": float(np.mean(e <= 0.05)),
            "within_0.10": float(np.mean(e <= 0.10)),
            "median_error": float(np.median(e)),
        }
    plot_kim_curves(
        curves, out / "accuracy.png", xlabel="Euclidean error / sqrt(area)",
        title=f"{N} generated chairs, {int(outlier_fraction * 100)}% outlier correspondences",
    )
    summary = {
        "correspondences": "generator ground truth at the samples, with outliers; "
        "'pairwise (1), no outliers' is the basis's own ceiling",
        "shapes": N,
        "set_aside": [{"id": a, "path": b, "reason": c} for a, b, c in coll.failures],
        "ordered_pairs": len(pairs),
        "basis_kinds": sorted({d.basis.kind for d in data}),
        "outlier_fraction": outlier_fraction,
        "latent_dim": int(lat.latent_dim),
        "recovery_seconds": t_rec,
        "recovery_iterations": int(rec.iterations),
        "extraction_seconds": t_ext,
        "total_seconds": time.perf_counter() - t_start,
        "accuracy": table,
        "evaluated_vertices_without_true_image": n_no_image,
        "outputs": {
            "network": str(out / "network.npz"),
            "plot": str(out / "accuracy.png"),
            "collection": str(coll_dir),
        },
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
