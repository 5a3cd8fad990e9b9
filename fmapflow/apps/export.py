"""Export a finished run to plain files: ``fmapflow export`` (:func:`export_run`).

What is written to ``DIR`` (every NPZ holds numeric and plain str arrays only: it loads
with ``numpy.load(path, allow_pickle=False)``):

``maps/<a>__<b>.npz`` / ``.csv``
    per selected pair (:meth:`~fmapflow.workflow.stored.StoredNetwork.export_pair`): the
    dense point map (``pointmap``: target file vertex id per source file vertex, -1 for
    vertices removed by cleaning), the functional map ``fmap`` (K, K), the ids ``source`` /
    ``target`` and the file vertex counts; the CSV has ``source_vertex,target_vertex`` rows.
``shapes/<id>.npz``
    per exported shape (:meth:`~fmapflow.workflow.stored.StoredNetwork.export_shape`):
    ``evecs``, ``evals``, ``mass``, ``vertex_ids``, ``latent`` (``Y_i``).
``meshes/<id>.ply`` (``ply=True``)
    the shape's file mesh (file vertex and face order) with vertex colours: the colour
    field of the template (its normalized xyz as RGB,
    :meth:`~fmapflow.workflow.stored.StoredNetwork.colour_field`) carried by the network's
    functional maps, ``f_t = Phi_t X_st Phi_s^+ f_s`` (clipped to [0, 1];
    :meth:`~fmapflow.workflow.stored.StoredNetwork.transfer_field`).  The template's own
    file shows the field itself; removed vertices are grey.
``meshes/<id>.coseg.ply`` (``coseg=DIR``)
    the file mesh with face colours by the co-segmentation labels ``DIR/<id>.seg``
    (``fmapflow coseg``; the palette of ``coseg.png``) and a ``label`` face property.
``transfer.png``
    the template and up to 8 exported shapes coloured by the carried field.
``export.json``
    what was written (pairs, shapes, template, files, the size estimate), the point-map
    ``conversion`` used and ``conversion_fallbacks`` (pairs mapped by the embedding alone
    because a mesh could not be read).

Selections: explicit pairs, every shape to one (``to``), or every ordered pair
(``all_pairs``, refused above :data:`ALL_CONFIRM_BYTES` of estimated output without
``yes``).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from trimesh.exchange.ply import export_ply

from ..config import stored_network_size
from ..errors import InputError
from ..evaluation.datasets import read_seg
from ..log import get_logger
from ..workflow.schema import level_path
from ..workflow.stored import StoredNetwork
from . import render as R
from .explore import _store

__all__ = ["ALL_CONFIRM_BYTES", "PICTURE_SHAPES", "estimate_bytes", "export_run",
           "parse_ids", "parse_pairs", "select_pairs", "shape_colours", "write_ply",
           "write_transfer_picture"]

log = get_logger("apps.export")

#: ``all_pairs`` exports estimated larger than this need ``yes=True`` (``--yes``).
ALL_CONFIRM_BYTES = 1 << 30
#: Shapes besides the template in ``transfer.png``.
PICTURE_SHAPES = 8


# -- what to export --------------------------------------------------------------------------
def parse_ids(text: str, where: str = "--shapes") -> list[str]:
    """``"a,b,c"`` -> ``["a", "b", "c"]`` (InputError when empty)."""
    ids = [t.strip() for t in str(text).split(",") if t.strip()]
    if not ids:
        raise InputError(f"{where}: no shape ids")
    return ids


def parse_pairs(text: str) -> list[tuple[str, str]]:
    """``"a:b,c:d"`` -> ``[("a", "b"), ("c", "d")]``."""
    out = []
    for k, tok in enumerate(parse_ids(text, "--pairs")):
        a, sep, b = tok.partition(":")
        if not sep or not a.strip() or not b.strip() or ":" in b:
            raise InputError(f"--pairs: item {k + 1} ({tok!r}) is not SOURCE:TARGET")
        out.append((a.strip(), b.strip()))
    return out


class _AllPairs(Sequence):
    """Every ordered pair (s, t), s != t, of ``ids``, without listing them."""

    def __init__(self, ids: list[str]):
        self.ids = list(ids)

    def __len__(self) -> int:
        return len(self.ids) * (len(self.ids) - 1)

    def __iter__(self) -> Iterator[tuple[str, str]]:
        return ((s, t) for s in self.ids for t in self.ids if s != t)

    def __getitem__(self, k):  # pragma: no cover -- Sequence protocol only
        n = len(self.ids)
        s, r = divmod(int(k), n - 1)
        return self.ids[s], self.ids[r + (r >= s)]


def select_pairs(st: StoredNetwork, *, pairs=None, to: str | None = None,
                 all_pairs: bool = False) -> Sequence[tuple[str, str]]:
    """The ordered pairs of a selection: ``pairs`` as given, every other shape -> ``to``,
    or every ordered pair (``all_pairs``); at most one of them (none: no pairs)."""
    given = [n for n, v in (("pairs", pairs), ("to", to), ("all", all_pairs)) if v]
    if len(given) > 1:
        raise InputError(f"give one of --pairs, --to and --all (got {' and '.join(given)})")
    ids = [str(s) for s in st.network.shape_ids]
    if all_pairs:
        return _AllPairs(ids)
    if to is not None:
        st.locate(to)
        return [(s, str(to)) for s in ids if s != str(to)]
    out = [(str(a), str(b)) for a, b in (pairs or [])]
    for a, b in out:
        st.locate(a), st.locate(b)
    return out


def _shapes_of(pairs) -> list[str]:
    if isinstance(pairs, _AllPairs):
        return list(pairs.ids)
    return list(dict.fromkeys(s for p in pairs for s in p))


# -- size estimate ----------------------------------------------------------------------------
def _row_counts(st: StoredNetwork) -> dict[str, int]:
    """Basis rows (kept vertices) of every shape, from the stored offsets alone."""
    ids, out = st.ids, {}
    for g in range(len(st.level1_groups)):
        d = st.store.read(level_path(1, g), "members", "offsets")
        for m, n in zip(d["members"], np.diff(d["offsets"]), strict=True):
            out[ids[int(m)]] = int(n)
    return out


def estimate_bytes(st: StoredNetwork, pairs, shapes, *, ply_shapes=(),
                   coseg_shapes=()) -> int:
    """Bytes an export will write, about (from the stored vertex counts; faces ~ 2n)."""
    n = _row_counts(st)
    K = stored_network_size(st.config)
    L = int(st.network.Y.shape[1])
    digits = {s: len(str(max(c - 1, 0))) for s, c in n.items()}
    pair_fixed = 8 * K * K + 1500  # fmap, ids, counts, npy and zip headers
    if isinstance(pairs, _AllPairs):
        nv = np.array([n[s] for s in pairs.ids], dtype=float)
        dv = np.array([digits[s] for s in pairs.ids], dtype=float)
        N = len(nv)  # sum over t != s of n_s (8 + d_s + d_t + 2): pointmap and CSV rows
        total = float(np.sum(nv * ((N - 1) * (10 + dv) + (dv.sum() - dv))))
        total += len(pairs) * pair_fixed
    else:
        total = float(sum(n[a] * (8 + digits[a] + digits[b] + 2) + pair_fixed
                          for a, b in pairs))
    total += sum(n[s] * (4 * K + 16) + 8 * L * K + 1500 for s in shapes)
    total += sum(42 * n[s] + 400 for s in ply_shapes)
    total += sum(54 * n[s] + 400 for s in coseg_shapes)
    return int(total)


def _size(b: float) -> str:
    for unit in ("bytes", "KB", "MB", "GB", "TB"):
        if b < 1000 or unit == "TB":
            return f"{b:.0f} {unit}" if unit == "bytes" else f"{b:.1f} {unit}"
        b /= 1000.0
    return ""  # pragma: no cover


# -- colours, meshes, picture -----------------------------------------------------------------
def shape_colours(st: StoredNetwork, template: str, shapes) -> dict[str, np.ndarray]:
    """{id: (file vertices, 3) RGB in [0, 1]}: the template's colour field on the template,
    carried to every other shape by the network (NaN at vertices removed by cleaning)."""
    field = st.colour_field(template)
    out = {}
    for sid in dict.fromkeys(str(s) for s in shapes):
        out[sid] = (field if sid == str(template) else
                    np.clip(st.transfer_field(template, sid, field), 0.0, 1.0))
    return out


def _rgba(colours: np.ndarray) -> np.ndarray:
    c = np.asarray(colours, dtype=float)
    c = np.where(np.isfinite(c), c, R._BASE)
    return np.column_stack([np.round(np.clip(c, 0, 1) * 255), np.full(len(c), 255)]
                           ).astype(np.uint8)


def write_ply(path: str | Path, vertices, faces, *, vertex_colours=None, face_colours=None,
              face_labels=None) -> Path:
    """A binary PLY of a triangle mesh, vertex and face order kept, with per-vertex or
    per-face RGB colours (floats in [0, 1], NaN: grey) and optional int ``label`` per face."""
    V, F = np.asarray(vertices, dtype=float), np.asarray(faces, dtype=np.int64)
    if vertex_colours is not None and face_colours is not None:
        raise InputError("write_ply: give vertex or face colours, not both")
    mesh = trimesh.Trimesh(V, F, process=False, validate=False)
    if vertex_colours is not None:
        if len(vertex_colours) != len(V):
            raise InputError(f"{path}: {len(vertex_colours)} colours for {len(V)} vertices")
        mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=_rgba(vertex_colours))
    elif face_colours is not None:
        if len(face_colours) != len(F):
            raise InputError(f"{path}: {len(face_colours)} colours for {len(F)} faces")
        mesh.visual = trimesh.visual.ColorVisuals(mesh, face_colors=_rgba(face_colours))
    if face_labels is not None:
        mesh.face_attributes["label"] = np.asarray(face_labels, dtype=np.int32)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    tmp.write_bytes(export_ply(mesh, encoding="binary"))
    os.replace(tmp, path)
    return path


def _read_coseg(folder: Path) -> dict[str, Any]:
    doc_path = folder / "coseg.json"
    if not folder.is_dir():
        raise InputError(f"--coseg {folder}: no such folder (fmapflow coseg --out writes it)")
    try:
        return json.loads(doc_path.read_text()) if doc_path.is_file() else {}
    except (OSError, ValueError) as exc:
        raise InputError(f"{doc_path}: cannot read ({exc})") from None


def write_transfer_picture(st: StoredNetwork, template: str, colours: dict, path,
                           shapes=None) -> Path:
    """``transfer.png``: the template and up to :data:`PICTURE_SHAPES` shapes (default the
    other keys of ``colours``) coloured by the carried field."""
    others = [s for s in (shapes if shapes is not None else colours) if s != str(template)]
    shown = [str(template), *others[:PICTURE_SHAPES]]
    meshes, cols = [], []
    for sid in shown:
        m = st.mesh(sid, check=True)
        meshes.append((m.vertices, m.faces))
        cols.append(colours[sid][st.vertex_ids(sid)])
    return R.render_colours(
        meshes, cols, [f"{shown[0]} (template)", *shown[1:]], path,
        suptitle=f"colour field of {shown[0]} carried by the network "
                 "(f_t = Phi_t X_st Phi_s^+ f_s)")


# -- the whole export -------------------------------------------------------------------------
def export_run(store, out, *, pairs=None, to: str | None = None, all_pairs: bool = False,
               shapes=None, ply: bool = False, template: str | None = None,
               coseg=None, yes: bool = False, conversion: str = "auto") -> dict[str, Any]:
    """Export a finished run to ``out`` (module docstring); returns ``export.json``'s dict.

    Parameters
    ----------
    store : path, RunStore or StoredNetwork
    out : path
    pairs : sequence of (source, target), optional
    to : str, optional
        Export every other shape -> ``to``.
    all_pairs : bool
        Every ordered pair (refused above :data:`ALL_CONFIRM_BYTES` without ``yes``).
    shapes : sequence of str or "all", optional
        Shapes whose ``shapes/<id>.npz`` (and meshes) to write (default: those of the pairs).
    ply : bool
        Write ``meshes/<id>.ply`` coloured by the template's carried colour field.
    template : str, optional
        The shape whose colour field is carried (default: the first exported shape).
    coseg : path, optional
        A ``fmapflow coseg --out`` folder: also ``meshes/<id>.coseg.ply``.
    conversion : {"auto", "embedding", "guided", "deformed", "parts"}
        How the point maps are taken from the network
        (:meth:`fmapflow.workflow.stored.StoredNetwork.transfer`); ``export.json`` records
        the one used.
    """
    st = _store(store)
    used = st.point_conversion(conversion)
    fallbacks = st.conversion_fallbacks
    sel = select_pairs(st, pairs=pairs, to=to, all_pairs=all_pairs)
    if shapes == "all" or (isinstance(shapes, Sequence) and list(shapes) == ["all"]):
        shapes = [str(s) for s in st.network.shape_ids]
    shapes = _shapes_of(sel) if shapes is None else [str(s) for s in shapes]
    for s in shapes:
        st.locate(s)
    if not shapes:
        raise InputError("nothing to export: give pairs (--pairs, --to or --all) or --shapes")
    template = shapes[0] if template is None else str(template)
    st.locate(template)
    meshes = list(dict.fromkeys([template, *shapes]))
    cdir = None if coseg is None else Path(coseg)
    cdoc = {} if cdir is None else _read_coseg(cdir)
    cshapes = [] if cdir is None else [s for s in meshes if (cdir / f"{s}.seg").is_file()]
    est = estimate_bytes(st, sel, shapes, ply_shapes=meshes if ply else (),
                         coseg_shapes=cshapes)
    log.info("export: %d pairs, %d shapes%s%s to %s: about %s", len(sel), len(shapes),
             ", PLY meshes" if ply else "", ", co-segmentation meshes" if cdir else "", out,
             _size(est))
    if all_pairs and not yes and est > ALL_CONFIRM_BYTES:
        raise InputError(f"--all would write about {_size(est)} ({len(sel)} pairs); add "
                         f"--yes to go ahead, or choose pairs with --pairs / --to")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for s in shapes:
        st.export_shape(s, out)
    step = max(1, len(sel) // 10)
    for k, (a, b) in enumerate(sel):
        st.export_pair(a, b, out, conversion=conversion)
        if (k + 1) % step == 0 and len(sel) > 20:
            log.info("export: %d of %d pairs", k + 1, len(sel))
    pictured = [template, *[s for s in shapes if s != template][:PICTURE_SHAPES]]
    colours = shape_colours(st, template, meshes if ply else pictured)
    written_ply = []
    if ply:
        for s in meshes:
            fm = st.mesh_file(s)
            written_ply.append(write_ply(out / "meshes" / f"{s}.ply", fm.vertices, fm.faces,
                                         vertex_colours=colours[s][: len(fm.vertices)]))
    written_seg = []
    if cdir is not None:
        missing = [s for s in meshes if s not in cshapes]
        if missing:
            log.warning("export: no co-segmentation for %d shapes (%s) in %s", len(missing),
                        ", ".join(missing[:5]) + (", ..." if len(missing) > 5 else ""), cdir)
        for s in cshapes:
            fm = st.mesh_file(s)
            lab = read_seg(cdir / f"{s}.seg", n_faces=len(fm.faces))
            pal = R.label_palette(int(cdoc.get("n_parts", int(lab.max()) + 1)))
            col = np.where((lab >= 0)[:, None], pal[np.clip(lab, 0, len(pal) - 1)], np.nan)
            written_seg.append(write_ply(out / "meshes" / f"{s}.coseg.ply", fm.vertices,
                                         fm.faces, face_colours=col, face_labels=lab))
    figure = write_transfer_picture(st, template, colours, out / "transfer.png", pictured)
    doc = {
        "store": str(st.path), "out": str(out), "template": template,
        "n_pairs": len(sel),
        **({} if isinstance(sel, _AllPairs) else {"pairs": [list(p) for p in sel]}),
        "all_pairs": bool(all_pairs), "shapes": shapes,
        "maps": str(out / "maps") if len(sel) else None,
        "ply": [str(p) for p in written_ply], "coseg_ply": [str(p) for p in written_seg],
        **({"part_names": cdoc["part_names"]} if "part_names" in cdoc else {}),
        "figure": str(figure), "estimate_bytes": est, "conversion": used,
        "conversion_fallbacks": st.conversion_fallbacks - fallbacks,
        "formula": "f_t = Phi_t X_st Phi_s^+ f_s, Phi_s^+ = Phi_s^T diag(mass)",
    }
    (out / "export.json").write_text(json.dumps(doc, indent=2))
    return doc

