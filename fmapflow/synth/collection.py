"""Write synthetic shape collections to disk, resumably and in parallel-safe chunks.

Layout of a collection folder ``DIR``::

    DIR/shapes/<id>.obj     polygon soup (``v`` and ``f`` lines only, 1-based, in order)
    DIR/labels/<id>.seg     one integer part label per face, in face order, one per line
    DIR/truth/<id>.npz      per-vertex ground truth, in vertex order:
                              part     int32 (n,)    part label (same table as .seg)
                              local    float64 (n,3) part-local coordinates in [0,1]^3
                              instance int32 (n,)    canonical instance number in the part
                              instance_local float64 (n,3) coordinates in [0,1]^3 in the
                                                     box of the vertex's instance
                              meta     str           JSON: id, family, style, index, seed,
                                                     pose, params, generator settings
    DIR/labels.json         the label table and the ground-truth conventions
    DIR/manifest.json       {"format", "generator", "labels",
                             "shapes": {id: {"shape", "labels", "truth", "family",
                                             "style", "index", "pose", "params"}}}

Ids are ``<family prefix>_<index:06d>`` (``chair_000123``), so sorted ids are stable.  The
true image of vertex v of shape A on shape B is the vertex of B with the same ``part``
nearest to ``local[v]``; the refined protocol then moves it to the vertex of the same
instance of B nearest to ``instance_local[v]``
(:func:`fmapflow.synth.chairs.true_correspondence`, e.g.
``true_correspondence(load_truth(a), load_truth(b))``); see :mod:`fmapflow.synth.chairs`
for the frames and instance conventions.

Every file is written to a hidden temporary name (``.<name>.<pid>.<random>.tmp``) and
renamed into place, so a killed run never leaves a half-written file under a real name; a
shape counts as present only when its three files exist (the ``.obj`` is renamed last).
The manifest is merged under an exclusive file lock, so several processes may write
disjoint index ranges into the same folder at once.
"""

from __future__ import annotations

import contextlib
import fcntl
import io
import json
import os
import time
import uuid
from collections import Counter
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..log import get_logger
from .chairs import (
    GENERATOR_VERSION,
    MAX_INDEX,
    PART_DESCRIPTIONS,
    PART_LABELS,
    GeneratedShape,
    canonical_family,
    family_of,
    generate_shape,
    sample_params,
    shape_from_params,
    shape_id,
)

__all__ = [
    "CollectionSummary",
    "write_collection",
    "iter_shapes",
    "write_shape",
    "shape_paths",
    "is_complete",
    "obj_text",
    "read_seg",
    "load_truth",
    "read_manifest",
    "labels_document",
]

log = get_logger(__name__)

MANIFEST_FORMAT = "fmapflow-synth-collection/1"
_PROGRESS_EVERY = 1000


@dataclass(frozen=True)
class CollectionSummary:
    """What :func:`write_collection` did.

    Attributes
    ----------
    out_dir : str
        The collection folder.
    family : str
        Requested family (``"mixed"`` possible).
    seed, start, count : int
        The index range ``start .. start + count - 1`` of seed ``seed``.
    written, skipped : int
        Shapes generated and written, and complete shapes left as they were.
    seconds : float
        Wall time.
    styles : dict
        Number of shapes of the range per style.
    manifest : str
        Path of the manifest.
    """

    out_dir: str
    family: str
    seed: int
    start: int
    count: int
    written: int
    skipped: int
    seconds: float
    styles: dict[str, int]
    manifest: str

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    def __str__(self) -> str:
        last = self.start + self.count - 1
        return (
            f"{self.family} seed {self.seed} indices {self.start}..{last}: "
            f"{self.written} written, {self.skipped} skipped in {self.seconds:.1f} s"
        )


def labels_document() -> dict[str, Any]:
    """Content of ``labels.json``: the label table and the truth conventions."""
    return {
        "labels": {str(k): v for k, v in PART_LABELS.items()},
        "descriptions": {str(k): v for k, v in PART_DESCRIPTIONS.items()},
        "frame": "+Y up, floor at y=0, +Z front, +X the sitter's left; shapes are scaled "
        "uniformly and yawed slightly about +Y (manifest 'pose')",
        "truth": "truth/<id>.npz: per-vertex 'part' (label), 'local' (coordinates in "
        "[0,1]^3 in the bounding box of all vertices of that part, in the part frame, "
        "before the pose; spans every instance, so instances and left/right are told "
        "apart), 'instance' (canonical number within the part: centred instances first by "
        "height, then by azimuth atan2(x,z) from the front toward +X), 'instance_local' "
        "(coordinates in [0,1]^3 in the box of the vertex's own instance). The true image "
        "of a vertex on another shape is that shape's vertex of the same part nearest in "
        "'local' (none if the part is absent); refined protocol: that vertex picks the "
        "instance, and the image is the vertex of that instance nearest in "
        "'instance_local'.",
    }


def shape_paths(out_dir: str | Path, sid: str) -> dict[str, Path]:
    """Paths of the three files of shape ``sid``: keys ``shape``, ``labels``, ``truth``."""
    d = Path(out_dir)
    return {
        "shape": d / "shapes" / f"{sid}.obj",
        "labels": d / "labels" / f"{sid}.seg",
        "truth": d / "truth" / f"{sid}.npz",
    }


def is_complete(out_dir: str | Path, sid: str) -> bool:
    """True iff all three files of ``sid`` exist under their final names."""
    return all(p.is_file() for p in shape_paths(out_dir, sid).values())


def iter_shapes(
    family: str = "chairs",
    *,
    count: int,
    seed: int,
    start: int = 0,
    **options: Any,
) -> Iterator[GeneratedShape]:
    """Generate shapes ``start .. start + count - 1`` in memory, one at a time.

    ``options`` go to :func:`fmapflow.synth.chairs.generate_shape`.
    """
    _check_range(start, count)
    for index in range(start, start + count):
        yield generate_shape(family, index, seed=seed, **options)


def obj_text(shape: GeneratedShape) -> str:
    """Wavefront OBJ text of a shape: comments, ``v`` lines, ``f`` lines (1-based)."""
    head = (
        f"# fmapflow synthetic shape {shape.id}: family {shape.family}, style {shape.style}\n"
        "# +Y up, +Z front, floor y=0; per-face part labels in labels/<id>.seg\n"
    )
    # one %-format over the whole array is several times faster than np.savetxt
    v = ("v %.6f %.6f %.6f\n" * shape.n_vertices) % tuple(shape.vertices.ravel().tolist())
    f = ("f %d %d %d\n" * shape.n_faces) % tuple((shape.faces + 1).ravel().tolist())
    return head + v + f


def _seg_text(labels: np.ndarray) -> str:
    return ("%d\n" * labels.shape[0]) % tuple(labels.tolist())


def _truth_bytes(shape: GeneratedShape, meta: dict[str, Any]) -> bytes:
    buf = io.BytesIO()
    # compressed: ~3 ms per shape buys a 6x smaller file (lattice coordinates repeat)
    np.savez_compressed(
        buf,
        part=shape.vertex_part.astype(np.int32),
        local=shape.vertex_local.astype(np.float64),
        instance=shape.vertex_instance.astype(np.int32),
        instance_local=shape.vertex_instance_local.astype(np.float64),
        meta=np.array(json.dumps(meta, sort_keys=True)),
    )
    return buf.getvalue()


def _atomic_write(path: Path, data: bytes | str) -> None:
    """Write to a hidden temporary file in the same folder, then rename over ``path``."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data.encode() if isinstance(data, str) else data)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def _entry(shape_or_params: GeneratedShape | tuple, sid: str, index: int) -> dict[str, Any]:
    if isinstance(shape_or_params, GeneratedShape):
        params, pose = shape_or_params.params, shape_or_params.pose
    else:
        params, pose = shape_or_params
    rel = {k: str(p) for k, p in shape_paths("", sid).items()}
    return {
        **rel,
        "family": params["family"],
        "style": params["style"],
        "index": int(index),
        "pose": pose,
        "params": params,
    }


def write_shape(
    out_dir: str | Path, shape: GeneratedShape, *, generator: dict[str, Any] | None = None
) -> dict[str, Any]:
    """Write the three files of one shape (atomically each; the ``.obj`` last).

    Parameters
    ----------
    out_dir : str or Path
        Collection folder (subfolders are created).
    shape : GeneratedShape
        The shape to write.
    generator : dict, optional
        Generator settings recorded in the truth file's ``meta``.

    Returns
    -------
    dict
        The shape's manifest entry.
    """
    paths = shape_paths(out_dir, shape.id)
    for p in paths.values():
        p.parent.mkdir(parents=True, exist_ok=True)
    entry = _entry(shape, shape.id, shape.index)
    meta = {"id": shape.id, "seed": shape.seed, "generator": generator or {}, **entry}
    _atomic_write(paths["truth"], _truth_bytes(shape, meta))
    _atomic_write(paths["labels"], _seg_text(shape.face_labels))
    _atomic_write(paths["shape"], obj_text(shape))
    return entry


def read_seg(path: str | Path) -> np.ndarray:
    """Per-face labels of a ``.seg`` file (int64)."""
    text = Path(path).read_text()
    try:
        return np.array(text.split(), dtype=np.int64)
    except ValueError as exc:
        raise InputError(f"{path}: not a list of integer labels ({exc})") from None


def load_truth(path: str | Path) -> dict[str, Any]:
    """Ground truth of one shape: arrays ``part``, ``local``, ``instance``,
    ``instance_local`` (see the module docstring) and the ``meta`` dict."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return {
                "part": z["part"].astype(np.int64),
                "local": z["local"],
                "instance": z["instance"].astype(np.int64),
                "instance_local": z["instance_local"],
                "meta": json.loads(str(z["meta"])),
            }
    except (OSError, KeyError, ValueError) as exc:
        raise InputError(f"{path}: not a fmapflow truth file ({exc})") from None


def read_manifest(out_dir: str | Path) -> dict[str, Any] | None:
    """The collection's manifest, or None if there is none."""
    path = Path(out_dir) / "manifest.json"
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: invalid JSON ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != MANIFEST_FORMAT:
        raise InputError(f"{path}: not a fmapflow synthetic-collection manifest")
    return data


@contextlib.contextmanager
def _locked(out_dir: Path) -> Iterator[None]:
    with open(out_dir / ".manifest.lock", "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _merge_manifest(out_dir: Path, generator: dict, entries: dict, *, replace: bool) -> Path:
    path = out_dir / "manifest.json"
    with _locked(out_dir):
        current = read_manifest(out_dir)
        shapes: dict[str, Any] = {}
        if current is not None and not replace:
            if current.get("generator") != generator:
                raise InputError(
                    f"{path}: written with generator settings {current.get('generator')}, "
                    f"not {generator}"
                )
            shapes = current.get("shapes", {})
        shapes.update(entries)
        doc = {
            "format": MANIFEST_FORMAT,
            "generator": generator,
            "labels": {str(k): v for k, v in PART_LABELS.items()},
            "shapes": dict(sorted(shapes.items())),
        }
        _atomic_write(path, json.dumps(doc, indent=1, sort_keys=False) + "\n")
    return path


def _check_range(start: int, count: int) -> None:
    if int(count) != count or count < 0:
        raise InputError(f"count must be a non-negative integer, got {count!r}")
    if int(start) != start or start < 0:
        raise InputError(f"start must be a non-negative integer, got {start!r}")
    if start + count - 1 > MAX_INDEX:
        raise InputError(f"indices must stay below {MAX_INDEX + 1} (ids have 6 digits)")


def write_collection(
    out_dir: str | Path,
    *,
    family: str = "chairs",
    count: int,
    seed: int,
    start: int = 0,
    overwrite: bool = False,
    yaw_jitter_deg: float = 3.0,
    scale_range: tuple[float, float] = (0.8, 1.25),
    edge_length: float | None = None,
) -> CollectionSummary:
    """Generate shapes ``start .. start + count - 1`` of ``seed`` into ``out_dir``.

    Shape *k* depends only on (family, seed, k) and the generator options, so a
    collection may be written in chunks (in parallel, into the same folder) and resumed:
    complete shapes are skipped unless ``overwrite``.

    Parameters
    ----------
    out_dir : str or Path
        Collection folder (created).
    family : str
        ``"chairs"``, ``"stools"``, ``"tables"`` or ``"mixed"``.
    count : int
        Number of shapes.
    seed : int
        Seed of the collection.
    start : int
        First index.
    overwrite : bool
        Regenerate shapes even when their files exist; also allows writing with generator
        settings different from those in an existing manifest (whose entries are then
        dropped).
    yaw_jitter_deg, scale_range, edge_length
        Generator options (see :func:`fmapflow.synth.chairs.generate_shape`); recorded in
        the manifest, and a folder holds shapes of one setting only.

    Returns
    -------
    CollectionSummary

    Raises
    ------
    InputError
        Bad options, or ``out_dir`` holds shapes from other generator settings (and not
        ``overwrite``).
    """
    family = canonical_family(family)
    _check_range(start, count)
    seed = int(seed)
    generator = {
        "version": GENERATOR_VERSION,
        "seed": seed,
        "yaw_jitter_deg": float(yaw_jitter_deg),
        "scale_range": [float(scale_range[0]), float(scale_range[1])],
        "edge_length": None if edge_length is None else float(edge_length),
    }
    out = Path(out_dir)
    known, replace = _prepare_folder(out, generator, overwrite=overwrite)
    gen_kwargs = {"yaw_jitter_deg": generator["yaw_jitter_deg"],
                  "scale_range": tuple(generator["scale_range"])}
    t0 = time.perf_counter()
    entries: dict[str, Any] = {}
    styles: Counter[str] = Counter()
    written = skipped = 0
    try:
        for n, index in enumerate(range(start, start + count), 1):
            sid = shape_id(family, index, seed=seed)
            fam = family_of(family, index, seed=seed)
            skip = not overwrite and is_complete(out, sid) and _same_generator(
                out, sid, known, generator
            )
            params, pose = sample_params(fam, index, seed=seed, **gen_kwargs)
            if skip:
                entries[sid] = _entry((params, pose), sid, index)
                skipped += 1
            else:
                shape = shape_from_params(
                    params, pose=pose, edge_length=edge_length, name=sid, index=index,
                    seed=seed,
                )
                entries[sid] = write_shape(out, shape, generator=generator)
                written += 1
            styles[entries[sid]["style"]] += 1
            if n % _PROGRESS_EVERY == 0:
                log.info("%s: %d/%d shapes (%d written, %d skipped)", out, n, count, written,
                         skipped)
    finally:
        # record whatever was done, also when interrupted: a rerun skips those shapes
        manifest = _merge_manifest(out, generator, entries, replace=replace)
    summary = CollectionSummary(
        out_dir=str(out), family=family, seed=seed, start=int(start), count=int(count),
        written=written, skipped=skipped, seconds=round(time.perf_counter() - t0, 3),
        styles=dict(sorted(styles.items())), manifest=str(manifest),
    )
    log.debug("%s", summary)  # the caller (CLI) reports it
    return summary


def _prepare_folder(out: Path, generator: dict, *, overwrite: bool) -> tuple[dict, bool]:
    """Create the folder layout and ``labels.json``; check the existing manifest.

    Returns
    -------
    known : dict
        Manifest entries of the shapes already written with these generator settings.
    replace : bool
        True iff the manifest of other settings is to be replaced (only with ``overwrite``).
    """
    for sub in ("shapes", "labels", "truth"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    _atomic_write(out / "labels.json", json.dumps(labels_document(), indent=1) + "\n")
    current = read_manifest(out)
    if current is None:
        return {}, False
    if current.get("generator") != generator:
        if not overwrite:
            raise InputError(
                f"{out / 'manifest.json'}: folder holds shapes of generator settings "
                f"{current.get('generator')}, not {generator}; use another folder or overwrite"
            )
        log.warning("%s: replacing a manifest of other generator settings", out)
        return {}, True
    return current.get("shapes", {}), False


def _same_generator(out: Path, sid: str, known: dict, generator: dict) -> bool:
    """An existing shape may be skipped iff it came from these generator settings.

    Shapes listed in the (already checked) manifest qualify; an unlisted one (its run was
    killed before the manifest was merged) is checked against its truth file.
    """
    if sid in known:
        return True
    try:
        meta = load_truth(shape_paths(out, sid)["truth"])["meta"]
    except InputError:
        return False  # unreadable: regenerate it
    if meta.get("generator") != generator:
        raise InputError(
            f"{shape_paths(out, sid)['truth']}: written with generator settings "
            f"{meta.get('generator')}, not {generator}; use another folder or overwrite"
        )
    return True
