"""What each ``fmapflow`` command does: parse its options, call one library function, log or
print the result."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..apps import explore
from ..apps.coseg_io import write_cosegmentation
from ..apps.export import export_run, parse_ids, parse_pairs
from ..apps.view import build_view, serve
from ..config import Config
from ..demos import run_demo, run_main_demo
from ..errors import InputError
from ..geometry import load_shape
from ..locations import is_url
from ..log import get_logger
from ..maps.pairwise import match_shapes
from ..network.data import load_correspondences
from ..network.solve import solve_network
from ..synth.collection import write_collection
from ..workflow.access import run_status
from ..workflow.run import run_collection
from ..workflow.stored import open_store

log = get_logger("fmapflow.cli")


def _D(name: str):
    """The default of a :class:`~fmapflow.config.Config` field: defaults live there only."""
    return Config.default(name)


def _cmd_generate(args: argparse.Namespace) -> int:
    summary = write_collection(
        args.out, family=args.family, count=args.count, seed=args.seed, start=args.start,
        overwrite=args.overwrite,
    )
    log.info("collection in %s: %s", args.out, summary)
    return 0


def _cmd_solve(args: argparse.Namespace) -> int:
    corr = load_correspondences(args.input)
    log.info(
        "%s: %d shapes, %d ordered pairs, K=%d, m=%d", args.input, corr.n_shapes,
        corr.n_pairs, corr.K, corr.C.shape[2],
    )
    net, report = solve_network(
        corr, lam=args.lam, method=args.method, sigma_cut=args.sigma_cut, mu=args.mu
    )
    net.save(args.out)
    log.info("wrote %s (latent dimension %d)", args.out, net.latent_dim)
    if args.report:
        Path(args.report).write_text(json.dumps(report, indent=2))
    return 0


def _opened(args: argparse.Namespace):
    """The ``--store`` of a reading command: opened with ``--storage-options`` or a URL,
    else the path itself (the apps open and check it)."""
    opts = getattr(args, "storage_options", None)
    if opts or is_url(args.store):
        return open_store(args.store, storage_options=opts)
    return args.store


def _reader(args: argparse.Namespace):
    """The ``--store`` of a reading command, opened (:func:`fmapflow.open_store`)."""
    return open_store(args.store, storage_options=args.storage_options)


def _cmd_demo(args: argparse.Namespace) -> int:
    if args.oracle:
        summary = run_demo(
            args.out, count=args.count or 20, seed=args.seed, outlier_fraction=args.outliers,
            basis_size=args.basis_size, samples=args.samples,
        )
    else:
        summary = run_main_demo(args.out, count=args.count or 120, workers=args.workers,
                                seed=args.seed)
    print(json.dumps(summary, indent=2))
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    summary = run_collection(
        args.input, args.store, config=_config_from(args), workers=args.workers,
        scheduler=args.scheduler, scheduler_file=args.scheduler_file,
        cluster=_cluster_from(args),
        overwrite=args.overwrite, wait=args.wait, progress=args.progress,
        storage_options=args.storage_options,
    )
    if args.summary:
        Path(args.summary).write_text(json.dumps(summary, indent=2))
    for f in summary["set_aside"]:
        log.warning("set aside %s (%s): %s", f["id"], f.get("path", "?"), f["reason"])
    log.info("network of %d shapes (latent dimension %s, %d levels) in %s",
             summary["n_shapes"], summary["latent_dim"], summary["levels"], args.store)
    return 0


def _cmd_status(args: argparse.Namespace) -> int:
    st = run_status(args.store, verify=args.verify, storage_options=args.storage_options)
    if args.json:
        print(json.dumps(st, indent=2))
        return 0 if st["finished"] else 3
    print(f"store    {st['store']} (created {st['created']})")
    print(f"inputs   {st['inputs']} shape files, {st.get('shapes', '?')} usable")
    if "levels" in st:
        print(f"levels   {st['levels']} (groups per level: {st['groups']})")
    probe = st.get("matcher_probe")
    if probe:
        scores = ", ".join(f"{s['matcher']} {s['score']:.3f}" for s in probe.get("scores", []))
        print(f"matcher  {probe['matcher']} (auto: probe of {len(probe.get('shapes', []))} "
              f"shapes, scores {scores})")
    for name, v in st["stages"].items():
        if isinstance(v, dict):
            mark = "done" if v["done"] == v["total"] else "open"
            print(f"  {name:<10} {v['done']:>6}/{v['total']:<6} {mark}")
        else:
            print(f"  {name:<10} {v}")
    for f in st.get("set_aside", []):
        print(f"set aside {f['id']} ({f.get('path', '?')}): {f['reason']}")
    for e in st.get("errors", []):
        print(f"failed   {e['task']}: {e['error']}")
    for d in st.get("damaged", []):
        print(f"damaged  {d['node']}: {d['reason']} (the next run redoes it)")
    run = st.get("running")
    if run is not None:
        print(f"running  pid {run.get('pid', '?')} on host {run.get('host', '?')} since "
              f"{run.get('started', '?')} ({run.get('command', '?')})"
              + (": no longer running, the next run takes its lock over"
                 if run.get("stale") else ""))
    print("finished" if st["finished"] else "not finished: rerun the same `fmapflow run` "
          "command to resume")
    return 0 if st["finished"] else 3


def _cmd_transfer(args: argparse.Namespace) -> int:
    out = _reader(args).transfer(args.source, args.target, _vertex_ids(args),
                                 conversion=args.conversion)
    sys.stdout.write("".join(f"{int(v)}\n" for v in out))
    return 0


def _cmd_match(args: argparse.Namespace) -> int:
    ids = _vertex_ids(args, required=False)
    if args.meshes:
        if len(args.meshes) != 2 or args.store:
            raise InputError("give two meshes (fmapflow match A.off B.off) or --store with "
                             "--source and --target")
        a, b = (load_shape(m) for m in args.meshes)
        out, name = match_shapes(a, b, matcher=args.matcher, vertices=ids,
                                 samples=args.samples, seed=args.seed)
        log.info("%s -> %s: %s matcher", a.id, b.id, name)
    else:
        if not (args.store and args.source and args.target):
            raise InputError("give --store, --source and --target (or two mesh files)")
        if args.matcher != "auto":
            raise InputError("--matcher is for two mesh files; a store uses its run's")
        if ids is None:
            raise InputError("give --vertices or --vertices-file (as for transfer)")
        out = _reader(args).match(args.source, args.target, ids)
    sys.stdout.write("".join(f"{int(v)}\n" for v in out))
    return 0


def _cmd_explore(args: argparse.Namespace) -> int:
    plot = not args.no_plot
    if args.action == "retrieve":
        res = explore.write_retrieval(_opened(args), args.query, _region_from(args),
                                      top=args.top, out=args.out, plot=plot, measure=args.measure)
        for r in res["results"]:
            log.info("%3d. %-24s %.4f", r["rank"], r["id"], r["score"])
    elif args.action == "interpolate":
        res = explore.write_interpolation(_opened(args), args.a, args.b, _region_from(args),
                                          t=args.t, top=args.top, out=args.out, plot=plot,
                                          measure=args.measure)
        for r in res["results"]:
            log.info("%3d. %-24s %.4f (t=%.2f)", r["rank"], r["id"], r["distance"],
                     r["line_position"])
    else:
        landmarks = args.landmarks
        res = explore.write_classes(
            _opened(args), landmarks=int(landmarks) if landmarks.isdigit() else
            [s for s in landmarks.split(",") if s], k=args.k, seed=args.seed, out=args.out,
            plot=plot, measure=args.measure)
        for q, members in enumerate(res["classes"]):
            log.info("class %d: %s", q, " ".join(members))
    log.info("wrote %s", args.out)
    return 0


def _cmd_coseg(args: argparse.Namespace) -> int:
    res = write_cosegmentation(_opened(args), out=args.out, threshold=args.threshold,
                               smoothness=args.smoothness, shapes=args.shapes,
                               plot=not args.no_plot, method=args.method,
                               max_parts=args.max_parts, n_parts=args.parts,
                               min_silhouette=args.min_silhouette,
                               merge_effect=args.merge_effect,
                               merge_area_ratio=args.merge_area_ratio,
                               merge_exclusive=args.merge_exclusive, heat=args.heat,
                               latent=args.latent)
    names = res.get("part_names")
    parts = (", ".join(names.get(str(k), f"part {k}") for k in range(res["n_parts"]))
             if names else " ".join(str(g) for g in res["parts"]))
    log.info("%d subspaces of (14); %d parts over %d shapes: %s", res["n_groups"],
             res["n_parts"], res["n_shapes"], parts)
    log.info("wrote %d .seg files, coseg.json%s to %s", len(res["segmented"]),
             ", coseg.png" if "figure" in res else "", args.out)
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    res = export_run(
        _opened(args), args.out, pairs=parse_pairs(args.pairs) if args.pairs else None,
        to=args.to, all_pairs=args.all, ply=args.ply, template=args.template,
        shapes=parse_ids(args.shapes) if args.shapes else None, coseg=args.coseg,
        yes=args.yes, conversion=args.conversion)
    log.info("wrote %d pairs, %d shapes%s, transfer.png (template %s) to %s",
             res["n_pairs"], len(res["shapes"]),
             f", {len(res['ply']) + len(res['coseg_ply'])} PLY meshes"
             if res["ply"] or res["coseg_ply"] else "", res["template"], args.out)
    return 0


def _cmd_view(args: argparse.Namespace) -> int:
    res = build_view(_opened(args), args.out, coseg=args.coseg, template=args.template,
                     max_shapes=args.max_shapes, pickable=args.pickable,
                     max_faces=args.max_faces, conversion=args.conversion)
    print(Path(res["page"]).resolve().as_uri(), flush=True)
    if args.serve:
        serve(args.out, port=args.port,
              announce=lambda url: print(f"serving {url} (Ctrl-C stops)", flush=True))
    return 0


def _config_from(args: argparse.Namespace) -> Config:
    return Config(
        basis_size=args.basis_size, samples=args.samples, group_size=args.group_size,
        basis_points=args.basis_points or None, interlatent_pairs=args.interlatent_pairs,
        levels=args.levels, matcher=args.matcher,
        latent_graph=args.latent_graph, latent_knn=args.latent_knn, pair_knn=args.pair_knn,
        grouping=args.grouping,
        correspondences=args.correspondences, seed=args.seed, initial=args.initial,
        refine_size=args.refine_size, refine_step=args.refine_step,
        latent_rank=args.latent_rank,
        refine_points=args.refine_points, refine_knn=args.refine_knn,
    )


_JOB_OPTIONS = ("jobs", "cores", "memory", "walltime", "queue", "account", "job_extra",
                "interface")


def _cluster_from(args: argparse.Namespace) -> dict | None:
    """``connect(cluster=...)`` keywords of ``--cluster slurm|pbs`` (None: local)."""
    given = [o for o in _JOB_OPTIONS if getattr(args, o) not in (None, [])]
    if args.cluster == "local":
        if given:
            raise InputError(f"--{given[0].replace('_', '-')} is for --cluster slurm or pbs")
        return None
    if args.jobs is None:
        raise InputError(f"--cluster {args.cluster} needs --jobs N (batch jobs to submit)")
    opts = {o: getattr(args, o) for o in given}
    return {"kind": args.cluster, "cores": None, "memory": None, "walltime": None,
            **opts, "job_extra": args.job_extra or ()}


def _vertex_ids(args: argparse.Namespace, *, required: bool = True) -> list[int] | None:
    """The vertex ids of ``--vertices`` or ``--vertices-file`` (None if neither and not
    ``required``)."""
    if args.vertices is None and args.vertices_file is None and not required:
        return None
    if (args.vertices is None) == (args.vertices_file is None):
        raise InputError("give exactly one of --vertices and --vertices-file")
    if args.vertices is not None:
        text, where = args.vertices.replace(",", " "), "--vertices"
    else:
        try:
            text, where = Path(args.vertices_file).read_text(), args.vertices_file
        except OSError as exc:
            raise InputError(f"{args.vertices_file}: cannot read: {exc}") from exc
    ids = []
    for k, tok in enumerate(text.split()):
        try:
            ids.append(int(tok))
        except ValueError:
            raise InputError(f"{where}: item {k + 1} ({tok!r}) is not a vertex id") from None
    if not ids:
        raise InputError(f"{where}: no vertex ids")
    return ids


def _id_list(text: str | None, where: str) -> list[int] | None:
    if text is None:
        return None
    ids = []
    for k, tok in enumerate(text.replace(",", " ").split()):
        try:
            ids.append(int(tok))
        except ValueError:
            raise InputError(f"{where}: item {k + 1} ({tok!r}) is not an integer id") from None
    if not ids:
        raise InputError(f"{where}: the region is empty (no ids)")
    return ids


def _region_from(args: argparse.Namespace) -> dict:
    given = [n for n in ("faces", "vertices", "part") if getattr(args, n) is not None]
    if len(given) > 1:
        raise InputError("give at most one of --faces, --vertices and --part")
    return {
        "faces": _id_list(args.faces, "--faces"),
        "vertices": _id_list(args.vertices, "--vertices"),
        "part": args.part, "labels": args.labels, "part_names": args.part_names,
    }
