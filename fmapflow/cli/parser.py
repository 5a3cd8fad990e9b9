"""The ``fmapflow`` argument parser: one builder per command (options, help texts)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from .. import __version__
from ..apps.explore import LATENT_CHOICES
from ..config import GROUPINGS, INITIAL_MAPS, LATENT_GRAPHS, LATENT_RANKS
from ..log import get_logger
from ..maps.registry import MATCHERS
from ..workflow.conversion import CONVERSIONS
from .commands import (
    _D,
    _cmd_coseg,
    _cmd_demo,
    _cmd_explore,
    _cmd_export,
    _cmd_generate,
    _cmd_match,
    _cmd_run,
    _cmd_solve,
    _cmd_status,
    _cmd_transfer,
    _cmd_view,
)

log = get_logger("fmapflow.cli")


DESCRIPTION = """\
fmapflow: consistent functional map networks for large heterogeneous shape collections
(Huang, Wang, Guibas 2014).

Typical use:
  fmapflow demo --out out/demo            generate a small chair collection and solve it
  fmapflow generate --family chairs --count 100 --seed 0 --out data/chairs
  fmapflow run --input data/chairs/shapes --store out/chairs.zarr   (your own meshes;
                                          rerun the same command to resume)
  fmapflow status --store out/chairs.zarr
  fmapflow transfer --store out/chairs.zarr --source 3 --target 17 --vertices 0,10,200
  fmapflow match --store out/chairs.zarr --source 3 --target 17 --vertices 0,10,200
                                          (the run's pairwise matcher alone, no network)
  fmapflow solve --input CORR.npz --out NET.npz   (your own correspondences)
  fmapflow explore retrieve --store out/chairs.zarr --query 3 --faces 10,11,12 --out out/q3
                                          (shape differences: retrieval, interpolation,
                                          classification; paper section 5.2)
  fmapflow coseg --store out/chairs.zarr --out out/coseg   (co-segmentation, section 5.1)
  fmapflow export --store out/chairs.zarr --out out/export --to 17 --ply
                                          (point maps, bases, coloured meshes as files)
  fmapflow view --store out/chairs.zarr --out out/view [--coseg out/coseg]
                                          (one HTML page: layout, 3-D viewers, picking)
"""


def _add_generate(sub) -> None:
    """The ``generate`` command."""
    g = sub.add_parser(
        "generate", help="write a synthetic shape collection with ground truth",
        description="Write procedurally generated man-made shapes (polygon soups) with per-face "
        "part labels and per-vertex ground-truth correspondences: DIR/shapes/<id>.obj, "
        "DIR/labels/<id>.seg, DIR/truth/<id>.npz, DIR/manifest.json. Shape k of a seed is the "
        "same whatever --count/--start, so large collections can be written in chunks; "
        "existing complete shapes are skipped.",
    )
    g.add_argument("--family", default="chairs", help="shape family (default: chairs)")
    g.add_argument("--count", type=int, required=True, help="number of shapes")
    g.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    g.add_argument("--start", type=int, default=0, help="index of the first shape (default 0)")
    g.add_argument("--out", required=True, help="output folder")
    g.add_argument("--overwrite", action="store_true", help="rewrite existing shapes")
    g.set_defaults(func=_cmd_generate)


def _add_solve(sub) -> None:
    """The ``solve`` command."""
    s = sub.add_parser(
        "solve", help="consistent maps from your own functional correspondences",
        description="Solve the single-level problem: low-rank recovery (7) then latent-basis "
        "extraction (8)-(9). Input CORR.npz: 'pairs' int (P,2), row (i,j) = shape i to shape j "
        "(shapes 0..N-1); 'C', 'D' float (P,K,m); optional 'basis_size' int (N,). Output "
        "NET.npz: 'Y' (N,L,K), 'Y_pinv' (N,K,L), 'latent_dim'; X_ij = Y_pinv[j] @ Y[i].",
    )
    s.add_argument("--input", required=True, help="correspondences CORR.npz")
    s.add_argument("--out", "--output", dest="out", required=True,
                   help="map network NET.npz to write (--output: the same)")
    s.add_argument("--method", default="admm", choices=["admm", "sdp", "cvxpy"],
                   help="solver of (7): admm (fast, default), sdp (paper's ADMM), cvxpy "
                   "(reference, small problems only)")
    s.add_argument("--lam", type=float, default=None,
                   help="weight of the L2,1 data term (default 1/sqrt(mean degree))")
    s.add_argument("--sigma-cut", type=float, default=_D("sigma_cut"),
                   help="drop singular values below this fraction of the largest (9) "
                   "(default %(default)s)")
    s.add_argument("--mu", type=float, default=_D("mu"),
                   help="orthogonality weight in (8) (default %(default)s)")
    s.add_argument("--report", default=None, help="write solver statistics as JSON here")
    s.set_defaults(func=_cmd_solve)


def _add_demo(sub) -> None:
    """The ``demo`` command."""
    d = sub.add_parser(
        "demo", help="the main job on an embedded default collection",
        description="Generate a synthetic chair collection (if absent), run the multi-level "
        "workflow on an embedded LocalCluster into a local Zarr store (out/demo/run.zarr; "
        "`fmapflow status` and `fmapflow transfer` work on it), and score the network against "
        "the generator's ground truth, next to the pairwise initial maps. Writes a JSON "
        "summary and a plot to --out. Rerunning resumes. With --oracle: the single-level "
        "solver alone on the generator's correspondences with planted outliers.",
    )
    d.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    d.add_argument("--count", type=int, default=None,
                   help="shapes (default 120; 20 with --oracle)")
    d.add_argument("--workers", type=int, default=None,
                   help="LocalCluster workers (default: one per core)")
    d.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    d.add_argument("--oracle", action="store_true",
                   help="single-level demo on ground-truth correspondences with outliers")
    d.add_argument("--outliers", type=float, default=0.2,
                   help="--oracle: fraction of correspondences replaced by outliers (0.2)")
    d.add_argument("--basis-size", type=int, default=_D("basis_size"),
                   help="--oracle: K (default %(default)s)")
    d.add_argument("--samples", type=int, default=_D("samples"),
                   help="--oracle: samples per shape (default %(default)s)")
    d.set_defaults(func=_cmd_demo)


def _add_run(sub) -> None:
    """The ``run`` command."""
    r = sub.add_parser(
        "run", help="consistent maps for a folder of meshes (multi-level, on Dask, resumable)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="""\
Compute the consistent functional map network of a shape collection into a Zarr store:
scan (load, validate, D2) -> D2 grouping -> per-group solves (bases, samples, automatic
pairwise correspondences, low-rank recovery (7), latent bases (8)) -> inter-latent maps (12)
-> upper-level solves -> composition (10). One level (a single group) for up to ~45 shapes,
more for larger collections (--levels).

Runs on an embedded LocalCluster (--workers, listening on 127.0.0.1 only), an existing
Dask cluster (--scheduler / --scheduler-file, started with `dask scheduler` and
`dask worker`; default: $DASK_SCHEDULER_ADDRESS when set) or SLURM / PBS batch jobs
(--cluster slurm|pbs --jobs N, see "batch jobs" below). The dashboard link is logged; on a
terminal each stage shows a live progress bar (--no-progress: log lines). Rerunning the same
command resumes: finished
work is verified and skipped, half-written work redone. Shapes that cannot be used are
reported and set aside.

Shape ids are the file names without extension (DIR/12.off -> 12; DIR/<id>/mesh.off -> <id>).
""",
    )
    r.add_argument("--input", required=True,
                   help="folder of meshes (OFF/OBJ/PLY/STL/GLB, searched recursively) or a "
                   "manifest (JSON {id: path} or 'id,path' lines); local, or an fsspec URL "
                   "(s3://bucket/shapes/)")
    r.add_argument("--store", required=True,
                   help="Zarr store to create or resume: a folder, or an fsspec URL "
                   "(s3://bucket/run.zarr; resume and the lock work there too)")
    r.add_argument("--levels", type=int, default=None,
                   help="hierarchy depth (default: from the collection size; 1 = single-level)")
    r.add_argument("--group-size", type=int, default=_D("group_size"),
                   help="shapes per group (default %(default)s)")
    r.add_argument("--basis-size", type=int, default=_D("basis_size"),
                   help="K, basis functions (default %(default)s)")
    r.add_argument("--samples", type=int, default=_D("samples"),
                   help="samples per shape (default %(default)s)")
    r.add_argument("--basis-points", type=int, default=_D("basis_points"),
                   help="point budget of a kNN basis (polygon soups, assemblies): its graph "
                   "is built on this many evenly spread surface samples and extended to the "
                   "vertices, so the cost does not grow with the mesh; 0 = every vertex is "
                   "a graph node (default %(default)s)")
    r.add_argument("--interlatent-pairs", type=int, default=_D("interlatent_pairs"),
                   help="shape pairs per latent-space pair in (12) (default %(default)s)")
    r.add_argument("--matcher", default=_D("matcher"), choices=["auto", *MATCHERS],
                   help="initial correspondences: "
                   + "; ".join(f"{name}: {m.summary}" for name, m in MATCHERS.items())
                   + "; auto: rigid or spectral from the meshes (default %(default)s)")
    r.add_argument("--grouping", default=_D("grouping"), choices=GROUPINGS,
                   help="how level-1 groups are formed: rigid = D2 neighbours compared by a "
                   "light rigid alignment (keeps shape families apart); d2 = D2 alone, as "
                   "in the paper (default %(default)s)")
    r.add_argument("--latent-graph", default=_D("latent_graph"), choices=LATENT_GRAPHS,
                   help="which latent-space pairs get an initial map at upper levels "
                   "(default %(default)s)")
    r.add_argument("--latent-knn", type=int, default=_D("latent_knn"),
                   help="k of that graph (default %(default)s)")
    r.add_argument("--initial", default=_D("initial"), choices=INITIAL_MAPS,
                   help="what each level-1 pair gives (7): samples (the matched farthest-point "
                   "samples, paper 4.1) or dense (the pull-back of the matcher's dense point "
                   "map in the reduced bases; default %(default)s)")
    r.add_argument("--refine-size", type=int, default=_D("refine_size"),
                   help="consistent refinement (Consistent ZoomOut) of every group's network "
                   "from K to this many eigenfunctions, and of the groups' representatives "
                   "at the levels above; <= K turns it off (default: the matcher's choice, "
                   "60 with the spectral matcher, 60 with rigid in a single-level run of "
                   "manifold meshes, off otherwise)")
    r.add_argument("--latent-rank", default=_D("latent_rank"), choices=LATENT_RANKS,
                   help="how (9) chooses a group's latent dimension: gap (the largest gap of "
                   "the singular values above the cut) or cut (all of them, the paper); "
                   "default: gap for collections of manifold meshes, cut otherwise")
    r.add_argument("--refine-step", type=int, default=_D("refine_step"),
                   help="eigenfunctions added per refinement step (default %(default)s)")
    r.add_argument("--refine-points", type=int, default=_D("refine_points"),
                   help="farthest-point vertices per shape of the refinement's point maps "
                   "(default %(default)s)")
    r.add_argument("--refine-knn", type=int, default=_D("refine_knn"),
                   help="refinement pairs: each shape with its k nearest group mates in D2 "
                   "(0 = all pairs; default %(default)s)")
    r.add_argument("--pair-knn", type=int, default=_D("pair_knn"),
                   help="match each shape only with its k nearest group mates in D2 (both "
                   "directions; 0 = all ordered pairs of a group; default %(default)s)")
    r.add_argument("--correspondences", default=None,
                   help="your own point correspondences (CSV 'source_id,source_vertex,"
                   "target_id,target_vertex', 0-based file vertex ids, or the same as .npz): "
                   "the pairs they cover use them instead of automatic matching")
    r.add_argument("--seed", type=int, default=_D("seed"),
                   help="random seed (default %(default)s)")
    where = r.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, default=None,
                       help="workers of the embedded LocalCluster (default: one per core)")
    where.add_argument("--scheduler", default=None,
                       help="address of a running Dask scheduler, e.g. tcp://10.0.0.5:8786")
    where.add_argument("--scheduler-file", default=None,
                       help="scheduler file of a running Dask cluster")
    hpc = r.add_argument_group(
        "batch jobs (dask-jobqueue: pip install 'fmapflow[hpc]')",
        "--cluster slurm|pbs submits --jobs batch jobs, each running one single-threaded\n"
        "Dask worker per core (OMP/OPENBLAS_NUM_THREADS=1), and cancels them when the run\n"
        "ends. The scheduler runs in this process (the login node), its dashboard on\n"
        "127.0.0.1:8787 (ssh -L 8787:127.0.0.1:8787 LOGIN-NODE). Options not given come\n"
        "from the jobqueue.slurm / jobqueue.pbs section of the Dask configuration, if any.")
    hpc.add_argument("--cluster", choices=["local", "slurm", "pbs"], default="local",
                     help="where the workers run (default %(default)s: --workers, --scheduler "
                     "or --scheduler-file)")
    hpc.add_argument("--jobs", type=int, default=None, help="batch jobs to submit")
    hpc.add_argument("--cores", type=int, default=None,
                     help="cores per job (= worker processes per job)")
    hpc.add_argument("--memory", default=None,
                     help="memory per job, e.g. 32GiB (split equally among its workers)")
    hpc.add_argument("--walltime", default=None, help="time limit per job, HH:MM:SS")
    hpc.add_argument("--queue", default=None, help="partition (SLURM) or queue (PBS)")
    hpc.add_argument("--account", default=None, help="account to charge (-A)")
    hpc.add_argument("--job-extra", action="append", default=None, metavar="DIRECTIVE",
                     help="another #SBATCH / #PBS directive, repeatable; write it with '=': "
                     "--job-extra=--constraint=haswell, --job-extra='-l place=scatter'")
    hpc.add_argument("--interface", default=None,
                     help="network interface of the scheduler and workers, e.g. ib0")
    r.add_argument("--overwrite", action="store_true",
                   help="delete an existing store and start again")
    r.add_argument("--wait", action="store_true",
                   help="when another run is writing the store (it holds STORE/.fmapflow.lock),"
                   " wait for it to end instead of stopping with an error")
    r.add_argument("--summary", default=None, help="also write the run summary as JSON here")
    bars = r.add_mutually_exclusive_group()
    bars.add_argument("--progress", dest="progress", action="store_true", default=None,
                      help="live progress bars per stage on stderr (default: when stderr is "
                      "a terminal and not -q, or FMAPFLOW_PROGRESS=1)")
    bars.add_argument("--no-progress", dest="progress", action="store_false",
                      help="progress lines in the log instead of bars (as when stderr is not "
                      "a terminal: CI, SLURM logs, pipes; or FMAPFLOW_PROGRESS=0)")
    r.set_defaults(func=_cmd_run)


def _add_status(sub) -> None:
    """The ``status`` command."""
    t = sub.add_parser(
        "status", help="what a run has done, what is left, what failed and why",
        description="Report the stages of a run store: tasks done/total per stage, shapes set "
        "aside with the reason, failed tasks. Exit code 0 when finished, 3 when not.",
    )
    t.add_argument("--store", required=True, help="the run's Zarr store")
    t.add_argument("--json", action="store_true", help="print JSON")
    t.add_argument("--verify", action="store_true",
                   help="verify the SHA-256 digest of every finished block (reads the whole "
                   "store); without it, a cheap check that every file of every finished "
                   "block still has the size it was written with. Failed blocks are listed "
                   "with the reason ('damaged' in --json)")
    t.set_defaults(func=_cmd_status)


_CONVERSION_HELP = (
    "how point maps are taken from the network: embedding = the target vertex nearest in "
    "the network's spectral (or latent) coordinates; guided = of the 20 nearest in them, "
    "the one nearest to where the run's matcher's alignment puts the point (needs the input "
    "meshes); deformed = guided, the alignment first bent onto the target within the "
    "network's shortlists (0.1-0.3 s more per pair); parts = deformed, then, when both "
    "shapes are polygon soups, each part mapped box to box onto the part it mostly lands in "
    "(a bar such as a rail only onto parts along its axis), and a part bent into a part of "
    "another shape that has its own counterpart moved to the nearest part shaped like it "
    "(else deformed); auto (default) = "
    "parts for runs of the rigid and upright matchers without user correspondences, else "
    "embedding. Within 0.10 on generated chairs parts beat `fmapflow match` by 5.0-8.5 "
    "points and deformed by 4.1-7.6 (deformed beat match "
    "by 0.3-2.9); on SHREC'07 airplane and fourleg deformed beat the embedding by 0.3-5.0")


def _add_transfer(sub) -> None:
    """The ``transfer`` command."""
    x = sub.add_parser(
        "transfer", help="map vertices of one shape to another through the network",
        description="Print, one per line, the target vertex id (0-based, as in the target "
        "file) of every given source vertex, through the network's functional map "
        "X = Y_target^+ Y_source (works across groups and levels), converted to points as "
        "--conversion says.",
    )
    x.add_argument("--store", required=True, help="a finished run's Zarr store")
    x.add_argument("--source", required=True, help="source shape id")
    x.add_argument("--target", required=True, help="target shape id")
    x.add_argument("--vertices", default=None, help="comma-separated source vertex ids")
    x.add_argument("--vertices-file", default=None, help="file with one source vertex id per line")
    x.add_argument("--conversion", choices=CONVERSIONS, default="auto",
                   help=_CONVERSION_HELP)
    x.set_defaults(func=_cmd_transfer)


def _add_match(sub) -> None:
    """The ``match`` command."""
    x = sub.add_parser(
        "match", help="the pairwise map of the matcher alone, without the network",
        description="Print, one per line, the target vertex id (0-based, as in the target "
        "file) of every given source vertex under the pairwise matcher alone -- what the "
        "network starts from, to compare with `fmapflow transfer`. On a store "
        "(--store --source --target --vertices, as for transfer) it uses the run's matcher, "
        "configuration and samples; on two mesh files (fmapflow match A.off B.off) the "
        "--matcher (auto: rigid or spectral from the meshes), all source vertices unless "
        "--vertices is given (-1: a vertex removed by cleaning).",
    )
    x.add_argument("meshes", nargs="*", metavar="MESH", help="source and target mesh files")
    x.add_argument("--store", default=None, help="a finished run's Zarr store")
    x.add_argument("--source", default=None, help="source shape id (with --store)")
    x.add_argument("--target", default=None, help="target shape id (with --store)")
    x.add_argument("--vertices", default=None, help="comma-separated source vertex ids")
    x.add_argument("--vertices-file", default=None, help="file with one source vertex id per line")
    x.add_argument("--matcher", default="auto", choices=["auto", *MATCHERS],
                   help="two mesh files: the matcher (default auto)")
    x.add_argument("--samples", type=int, default=_D("samples"),
                   help="two mesh files: the matcher's samples (default %(default)s)")
    x.add_argument("--seed", type=int, default=_D("seed"),
                   help="two mesh files: random seed (default %(default)s)")
    x.set_defaults(func=_cmd_match)


def _add_explore(sub) -> None:
    """The ``explore`` command."""
    e = sub.add_parser(
        "explore", help="shape differences on a finished run: retrieval, interpolation, classes",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="""\
Explore a finished run with shape difference operators (paper section 5.2):
  retrieve     rank shapes by how little the map from the query distorts a region of
               interest on it (Figure 10): DIR/retrieval.json, DIR/retrieval.png
  interpolate  shapes between (or beyond) a and b at position t of the line from a's
               region function g to D_ab g (Figure 11): DIR/interpolation.json,
               DIR/interpolation.png, DIR/interpolation_plot.png
  classify     k-means classes of shape-difference descriptors against landmark shapes
               (Figure 12): DIR/classes.json, DIR/classes.png
The region is given as file face ids (--faces), file vertex ids (--vertices, 0-based as in
the file) or a part (--part, with --labels or a generated collection's labels/; a number,
or a name of the label table: --part-names or the collection's labels.json); without any
of them the whole shape is used.
""",
    )
    esub = e.add_subparsers(dest="action", metavar="ACTION", required=True)

    def region_opts(q, on: str) -> None:
        q.add_argument("--store", required=True, help="a finished run's Zarr store")
        q.add_argument("--faces", default=None,
                       help=f"comma-separated face ids of {on} (0-based, file order)")
        q.add_argument("--vertices", default=None,
                       help=f"comma-separated vertex ids of {on} (0-based, file order)")
        q.add_argument("--part", default=None,
                       help=f"part of {on}: its faces with this label, given as a number "
                       "(3) or a name of the collection's label table (leg; "
                       "case-insensitive, plurals accepted)")
        q.add_argument("--labels", default=None,
                       help="per-face labels (.seg) for --part (default: the collection's "
                       "labels/<id>.seg next to shapes/)")
        q.add_argument("--part-names", default=None, metavar="FILE",
                       help="label table for a named --part: JSON {\"name\": label} or "
                       "{\"label\": \"name\"} (default: labels.json beside the --labels "
                       "file or beside shapes/, as a generated collection has)")
        q.add_argument("--top", type=int, default=10, help="shapes reported (default 10)")
        q.add_argument("--out", required=True, help="output folder")
        q.add_argument("--no-plot", action="store_true", help="write the JSON only")

    def measure_opt(q):
        q.add_argument("--measure", choices=["area", "curvature"], default="area",
                       help="inner product of the shape differences: area (default) or the "
                       "paper's mean-curvature weighting (computed once per store, about "
                       "50 ms per shape, and kept in it)")

    er = esub.add_parser("retrieve", help="ROI-driven retrieval (Figure 10)",
                         description="Rank every other shape j by ||D_qj g - g|| (ascending), "
                         "g the region function on the query q.")
    er.add_argument("--query", required=True, help="query shape id")
    region_opts(er, "the query")
    measure_opt(er)
    er.set_defaults(func=_cmd_explore)

    ei = esub.add_parser("interpolate", help="interpolation / extrapolation (Figure 11)",
                         description="Rank shapes j by ||D_aj g - ((1 - t) g + t D_ab g)||, g "
                         "the region function on a.")
    ei.add_argument("--a", required=True, help="source shape id")
    ei.add_argument("--b", required=True, help="target shape id")
    ei.add_argument("--t", type=float, default=0.5,
                    help="position on the line (0.5 interpolates, 2 extrapolates; default 0.5)")
    region_opts(ei, "shape a")
    measure_opt(ei)
    ei.set_defaults(func=_cmd_explore)

    ec = esub.add_parser("classify", help="unsupervised classes (Figure 12)",
                         description="Descriptors (D_l1j g_1, ..., D_lmj g_m) of every shape j "
                         "against landmark shapes l (g: the whole landmark), clustered by k-means.")
    ec.add_argument("--store", required=True, help="a finished run's Zarr store")
    ec.add_argument("--k", type=int, default=3, help="number of classes (default 3)")
    ec.add_argument("--landmarks", default="3",
                    help="number of landmarks (farthest D2 points) or comma-separated ids "
                    "(default 3)")
    ec.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    ec.add_argument("--out", required=True, help="output folder")
    ec.add_argument("--no-plot", action="store_true", help="write the JSON only")
    measure_opt(ec)
    ec.set_defaults(func=_cmd_explore)


def _add_coseg(sub) -> None:
    """The ``coseg`` command."""
    c = sub.add_parser(
        "coseg", help="consistent co-segmentation of a finished run (paper section 5.1)",
        description="Group the latent functions of the network into consistent functional "
        "subspaces (merging score (14), --threshold). --method subspaces (the paper's) labels "
        "the faces of every shape by a Potts MRF (15)-(17) over the subspaces present on it; "
        "--method refined (default) first clusters the faces of all shapes by their latent "
        "coordinates (parts that (14) cannot tell apart because they always occur together, "
        "like seat and back), the number of parts chosen by silhouette, then merges repeated "
        "instances (left and right legs) and solves the same MRF. Writes DIR/<id>.seg (one "
        "label per face of the shape's file, 0-based parts, the same label the same part on "
        "every shape; -1 for faces removed by cleaning), DIR/coseg.json (subspaces, parts, "
        "the parts present on each shape, label counts) and DIR/coseg.png (up to 12 shapes "
        "coloured by label).",
    )
    c.add_argument("--store", required=True, help="a finished run's Zarr store")
    c.add_argument("--out", required=True, help="output folder")
    c.add_argument("--threshold", type=float, default=0.9,
                   help="merging threshold of (14) (default 0.9, the paper's)")
    c.add_argument("--smoothness", type=float, default=1.0,
                   help="factor on the pairwise term (default 1)")
    c.add_argument("--shapes", type=int, default=None,
                   help="segment only the first N shapes of the network (groups still from "
                   "all shapes; default all)")
    c.add_argument("--method", choices=["refined", "subspaces"], default="refined",
                   help="refined (default): latent-coordinate clustering after (14); "
                   "subspaces: the paper's MRF over the (14) subspaces only")
    c.add_argument("--max-parts", type=int, default=8,
                   help="most parts the clustering may find (default 8; refined only)")
    c.add_argument("--parts", type=int, default=None,
                   help="force this number of clusters instead of choosing it by silhouette "
                   "(refined only; instance merging may still join some)")
    c.add_argument("--min-silhouette", type=float, default=0.25,
                   help="when no number of clusters reaches this silhouette the collection "
                   "is one part (default 0.25, 'no substantial structure'; refined only)")
    c.add_argument("--merge-effect", type=float, default=0.4,
                   help="clusters whose face signatures differ by less than this effect "
                   "size (Cohen's d) and cover about equal areas are instances of one part, "
                   "measured on an MRF segment per cluster (default 0.4; 0 = never merge)")
    c.add_argument("--merge-area-ratio", type=float, default=0.35,
                   help="... and whose areas differ by less than this |log ratio| (median "
                   "over the shapes; default 0.35, within a factor 1.4)")
    c.add_argument("--merge-exclusive", action="store_true",
                   help="also merge parts that are variants of one part on different shapes "
                   "(almost never on the same shape, touching the same parts: legs on some "
                   "chairs, a swivel base on others), as benchmarks such as COSEG label "
                   "them (refined only)")
    c.add_argument("--heat", type=float, default=8.0,
                   help="heat-kernel smoothing of the face indicators (default 8)")
    c.add_argument("--latent", choices=list(LATENT_CHOICES), default="coarse",
                   help="a refined run (--refine-size) is read at its basis size (coarse, "
                   "default, robust on man-made shapes: a single-level run's network "
                   "before the refinement, a deeper one's coarse latent functions) or "
                   "through all of the refined network's (all: more parts on organic "
                   "shapes)")
    c.add_argument("--no-plot", action="store_true", help="no coseg.png")
    c.set_defaults(func=_cmd_coseg)


def _add_export(sub) -> None:
    """The ``export`` command."""
    x = sub.add_parser(
        "export", help="write maps, bases and coloured meshes of a finished run as plain files",
        description="Export a finished run: per selected pair DIR/maps/<a>__<b>.npz (pointmap: "
        "target file vertex id per source file vertex, -1 removed; fmap K x K; source, "
        "target, source_vertices, target_vertices) and DIR/maps/<a>__<b>.csv "
        "(source_vertex,target_vertex); per shape DIR/shapes/<id>.npz (evecs, evals, mass, "
        "vertex_ids, latent); with --ply DIR/meshes/<id>.ply, the file mesh with the "
        "template's colour field (xyz as RGB) carried by the functional maps; with --coseg "
        "DIR/meshes/<id>.coseg.ply coloured by part; always DIR/transfer.png and "
        "DIR/export.json. NPZ files hold plain arrays (numpy.load(..., allow_pickle=False)).",
    )
    x.add_argument("--store", required=True, help="a finished run's Zarr store")
    x.add_argument("--out", required=True, help="output folder")
    sel = x.add_mutually_exclusive_group()
    sel.add_argument("--pairs", default=None, metavar="A:B,C:D",
                     help="comma-separated SOURCE:TARGET shape id pairs")
    sel.add_argument("--to", default=None, metavar="ID",
                     help="every other shape of the network -> this one")
    sel.add_argument("--all", action="store_true",
                     help="every ordered pair (prints a size estimate; above ~1 GB needs --yes)")
    x.add_argument("--yes", action="store_true", help="go ahead with a large --all export")
    x.add_argument("--shapes", default=None, metavar="IDS",
                   help="comma-separated shape ids (or 'all') whose shapes/<id>.npz and "
                   "meshes to write (default: the shapes of the selected pairs)")
    x.add_argument("--ply", action="store_true",
                   help="write meshes/<id>.ply with the carried colour field")
    x.add_argument("--template", default=None, metavar="ID",
                   help="shape whose colour field is carried (default: the first exported)")
    x.add_argument("--coseg", default=None, metavar="DIR",
                   help="a `fmapflow coseg --out` folder: also meshes/<id>.coseg.ply")
    x.add_argument("--conversion", choices=CONVERSIONS, default="auto",
                   help=_CONVERSION_HELP)
    x.set_defaults(func=_cmd_export)


def _add_view(sub) -> None:
    """The ``view`` command."""
    v = sub.add_parser(
        "view", help="a browser view of a finished run: one self-contained HTML page",
        description="Write DIR/index.html, a static page (no server, no network needed): the "
        "collection laid out by the first two principal components of its D2 descriptors "
        "(coloured by level-1 group, id on hover) and up to --max-shapes shapes (spread ones "
        "when there are more) in 3-D viewers, coloured by a co-segmentation (--coseg) or "
        "else by the --template's colour field (xyz as RGB) carried by the network. Clicking "
        "a shape snaps to the nearest of its precomputed farthest-point vertices and marks "
        "its images on every other shape (the network's point transfer). Also DIR/view.json "
        "(what is shown). Meshes over --max-faces faces are decimated for display.",
    )
    v.add_argument("--store", required=True, help="a finished run's Zarr store")
    v.add_argument("--out", required=True, help="output folder")
    v.add_argument("--coseg", default=None, metavar="DIR",
                   help="a `fmapflow coseg --out` folder: colour the shapes by part")
    v.add_argument("--template", default=None, metavar="ID",
                   help="shape whose colour field is carried (default: the first); always "
                   "shown")
    v.add_argument("--max-shapes", type=int, default=24,
                   help="3-D viewers at most (default %(default)s)")
    v.add_argument("--pickable", type=int, default=300,
                   help="farthest-point vertices per shown shape whose images are "
                   "precomputed (default %(default)s)")
    v.add_argument("--max-faces", type=int, default=20_000,
                   help="faces a viewer draws at most (default %(default)s)")
    v.add_argument("--conversion", choices=CONVERSIONS, default="guided",
                   help="point-map conversion of the images (default guided: ~0.02 s a pair; "
                   "parts, `fmapflow transfer`'s default for rigid runs, ~0.3 s a pair); "
                   "see `fmapflow transfer --help`")
    v.add_argument("--serve", action="store_true",
                   help="then serve DIR over HTTP on 127.0.0.1 and print the URL (Ctrl-C stops)")
    v.add_argument("--port", type=int, default=0,
                   help="--serve: port (default 0: a free one)")
    v.set_defaults(func=_cmd_view)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="fmapflow", description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--version", action="version", version=f"fmapflow {__version__}")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    p.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_CommandParser)
    for add in (_add_generate, _add_solve, _add_demo, _add_run, _add_status, _add_transfer,
                _add_match, _add_explore, _add_coseg, _add_export, _add_view):
        add(sub)
    _add_storage_options(sub)
    return p


def _json_object(text: str) -> dict:
    """``--storage-options``: a JSON object, or ``@FILE`` holding one."""
    try:
        raw = Path(text[1:]).read_text() if text.startswith("@") else text
        value = json.loads(raw)
    except (OSError, ValueError) as exc:
        raise argparse.ArgumentTypeError(f"not a JSON object or @file: {exc}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError("must be a JSON object ({...})")
    return value


def _add_storage_options(sub) -> None:
    """``--storage-options`` on every command (and explore action) that takes ``--store``."""
    for parser in sub.choices.values():
        nested = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        for action in nested:
            _add_storage_options(action)
        if any("--store" in a.option_strings for a in parser._actions):
            parser.add_argument(
                "--storage-options", type=_json_object, default=None, metavar="JSON",
                help="fsspec options for s3:// / gs:// ... URLs given as --store or --input, "
                "e.g. '{\"endpoint_url\": \"http://minio:9000\"}' or @options.json; they go "
                "to the workers with the tasks and are never stored. Credentials are better "
                "left to the environment (AWS_ACCESS_KEY_ID, AWS_ENDPOINT_URL, "
                "GOOGLE_APPLICATION_CREDENTIALS), which workers inherit")


def _log_options() -> argparse.ArgumentParser:
    """-v / -q of every command, after the command (``fmapflow run ... -v``): own dests,
    unset unless given, so main() adds them to those given before the command."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-v", "--verbose", dest="verbose_after", action="count",
                        default=argparse.SUPPRESS, help="more log output (-vv: Dask's too)")
    common.add_argument("-q", "--quiet", dest="quiet_after", action="store_true",
                        default=argparse.SUPPRESS, help="only warnings and errors")
    return common


class _CommandParser(argparse.ArgumentParser):
    """The parser of a command (and of an ``explore`` action): with :func:`_log_options`."""

    def __init__(self, *args, **kwargs):
        kwargs["parents"] = [*kwargs.get("parents", ()), _log_options()]
        super().__init__(*args, **kwargs)
