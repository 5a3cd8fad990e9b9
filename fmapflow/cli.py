"""The ``fmapflow`` command line: thin wrappers around the Python API.

Every subcommand parses its options, calls one library function and logs what it did.
Run ``fmapflow <command> --help`` for the options of each command.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from . import __version__
from .errors import FmapflowError
from .log import configure, get_logger

log = get_logger("fmapflow.cli")

DESCRIPTION = """\
fmapflow: consistent functional map networks for large heterogeneous shape collections
(Huang, Wang, Guibas 2014).

Typical use:
  fmapflow demo --out out/demo            generate a small chair collection and solve it
  fmapflow generate --family chairs --count 100 --seed 0 --out data/chairs
  fmapflow solve --input CORR.npz --output NET.npz   (your own correspondences)
"""


def _cmd_generate(args: argparse.Namespace) -> int:
    from .synth.collection import write_collection

    summary = write_collection(
        args.out, family=args.family, count=args.count, seed=args.seed, start=args.start,
        overwrite=args.overwrite,
    )
    log.info("collection in %s: %s", args.out, summary)
    return 0


def _cmd_solve(args: argparse.Namespace) -> int:
    from .network.data import load_correspondences
    from .network.solve import solve_network

    corr = load_correspondences(args.input)
    log.info(
        "%s: %d shapes, %d ordered pairs, K=%d, m=%d", args.input, corr.n_shapes,
        corr.n_pairs, corr.K, corr.C.shape[2],
    )
    net, report = solve_network(
        corr, lam=args.lam, method=args.method, sigma_cut=args.sigma_cut, mu=args.mu
    )
    net.save(args.output)
    log.info("wrote %s (latent dimension %d)", args.output, net.latent_dim)
    if args.report:
        Path(args.report).write_text(json.dumps(report, indent=2))
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from .pipeline import run_demo

    summary = run_demo(
        args.out, count=args.count, seed=args.seed, outlier_fraction=args.outliers,
        basis_size=args.basis_size, samples=args.samples,
    )
    print(json.dumps(summary, indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="fmapflow", description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--version", action="version", version=f"fmapflow {__version__}")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    p.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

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

    s = sub.add_parser(
        "solve", help="consistent maps from your own functional correspondences",
        description="Solve the single-level problem: low-rank recovery (7) then latent-basis "
        "extraction (8)-(9). Input CORR.npz: 'pairs' int (P,2), row (i,j) = shape i to shape j "
        "(shapes 0..N-1); 'C', 'D' float (P,K,m); optional 'basis_size' int (N,). Output "
        "NET.npz: 'Y' (N,L,K), 'Y_pinv' (N,K,L), 'latent_dim'; X_ij = Y_pinv[j] @ Y[i].",
    )
    s.add_argument("--input", required=True, help="correspondences CORR.npz")
    s.add_argument("--output", required=True, help="map network NET.npz to write")
    s.add_argument("--method", default="admm", choices=["admm", "sdp", "cvxpy"],
                   help="solver of (7): admm (fast, default), sdp (paper's ADMM), cvxpy "
                   "(reference, small problems only)")
    s.add_argument("--lam", type=float, default=None,
                   help="weight of the L2,1 data term (default 1/sqrt(mean degree))")
    s.add_argument("--sigma-cut", type=float, default=0.1,
                   help="drop singular values below this fraction of the largest (9)")
    s.add_argument("--mu", type=float, default=100.0, help="orthogonality weight in (8)")
    s.add_argument("--report", default=None, help="write solver statistics as JSON here")
    s.set_defaults(func=_cmd_solve)

    d = sub.add_parser(
        "demo", help="the main job on an embedded default collection",
        description="Generate a small synthetic chair collection (if absent), compute bases, "
        "samples and correspondences, solve the consistent map network and score it against "
        "the generator's ground truth. Writes the network, a JSON summary and a plot to --out.",
    )
    d.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    d.add_argument("--count", type=int, default=20, help="shapes (default 20)")
    d.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    d.add_argument("--outliers", type=float, default=0.2,
                   help="fraction of correspondences replaced by outliers (default 0.2)")
    d.add_argument("--basis-size", type=int, default=30, help="K (default 30)")
    d.add_argument("--samples", type=int, default=60, help="samples per shape (default 60)")
    d.set_defaults(func=_cmd_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    configure(-1 if args.quiet else args.verbose)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except FmapflowError as exc:
        log.error("%s", exc)
        return 1
    except KeyboardInterrupt:
        log.error("interrupted")
        return 130


if __name__ == "__main__":
    sys.exit(main())
