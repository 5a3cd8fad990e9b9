"""Part names: a collection's label table, so a part can be named (``leg``) or numbered (``2``).

A *label table* maps the integer part labels of per-face ``.seg`` files to names.  It is
read from a JSON file in either orientation, ``{"label": "name"}`` or ``{"name": label}``
(a generated collection's ``DIR/labels.json``, ``{"labels": {"0": "seat", ...}, ...}``, is
the first kind under the key ``"labels"``; a JSON list ``["seat", "back", ...]`` numbers
the names from 0).

Where a table is looked for (:func:`find_label_table`), first found wins:

1. the table given explicitly (``part_names=`` / ``--part-names FILE``, or a dict);
2. ``labels.json`` beside the labels file (its folder, then the folder above: a generated
   collection's ``DIR/labels/<id>.seg`` has ``DIR/labels.json``);
3. ``labels.json`` beside the shapes' folder (``DIR/shapes/<id>.obj`` -> ``DIR/labels.json``,
   the generated layout).

Names match case-insensitively, with ``_`` / ``-`` read as spaces and a plural accepted for
its singular and the other way round (``legs`` finds ``leg``).  Several labels with one name
are one part (their faces together).
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError

__all__ = [
    "TABLE_FILE",
    "read_label_table",
    "label_table",
    "table_candidates",
    "find_label_table",
    "resolve_part",
    "vote_part_names",
]

#: File name of a collection's label table (written by :mod:`fmapflow.synth.collection`).
TABLE_FILE = "labels.json"

_INT = re.compile(r"[+-]?\d+")
_FORMAT = 'JSON {"name": label} or {"label": "name"}'


def _as_label(x) -> int | None:
    """An integer label from a JSON key or value, or None."""
    if isinstance(x, bool):
        return None
    if isinstance(x, int | np.integer):
        return int(x)
    if isinstance(x, float) and x.is_integer():
        return int(x)
    if isinstance(x, str) and _INT.fullmatch(x.strip()):
        return int(x.strip())
    return None


def label_table(obj: Any, where: str = "the label table") -> dict[int, str]:
    """A label table ``{label: name}`` from parsed JSON (module docstring for the forms)."""
    if isinstance(obj, Mapping) and isinstance(obj.get("labels"), Mapping | list):
        obj = obj["labels"]  # a generated collection's labels.json
    if isinstance(obj, list):
        obj = {str(k): v for k, v in enumerate(obj) if v is not None}
    if not isinstance(obj, Mapping) or not obj:
        raise InputError(f"{where}: not a label table ({_FORMAT})")
    items = list(obj.items())
    if all(_as_label(k) is not None and isinstance(v, str) and v.strip() for k, v in items):
        return {_as_label(k): v.strip() for k, v in items}
    if all(isinstance(k, str) and k.strip() and _as_label(v) is not None for k, v in items):
        return {_as_label(v): k.strip() for k, v in items}
    raise InputError(f"{where}: not a label table: every entry must be label -> name or "
                     f"every entry name -> label ({_FORMAT})")


def read_label_table(path: str | Path) -> dict[int, str]:
    """The label table ``{label: name}`` in a JSON file (module docstring)."""
    path = Path(path)
    try:
        obj = json.loads(path.read_text())
    except OSError as exc:
        raise InputError(f"{path}: cannot read the label table: {exc}") from None
    except ValueError as exc:
        raise InputError(f"{path}: not JSON ({exc}); a label table is {_FORMAT}") from None
    return label_table(obj, str(path))


def table_candidates(shape_path=None, labels=None) -> list[Path]:
    """Where a collection's ``labels.json`` is looked for, in order (module docstring)."""
    out: list[Path] = []
    if isinstance(labels, str | Path):
        p = Path(labels)
        out += [p.parent / TABLE_FILE, p.parent.parent / TABLE_FILE]
    if shape_path is not None:
        out.append(Path(shape_path).parent.parent / TABLE_FILE)
    seen: set[Path] = set()
    return [p for p in out if not (p in seen or seen.add(p))]


def find_label_table(*, shape_path=None, labels=None, part_names=None
                     ) -> tuple[dict[int, str] | None, str, list[Path]]:
    """``(table or None, where it came from, the files looked for)``.

    ``part_names``: a path to a JSON table or an already parsed table (a dict or list); given,
    it is the table (the other places are not looked at)."""
    if part_names is not None:
        if isinstance(part_names, str | Path):
            return read_label_table(part_names), str(part_names), [Path(part_names)]
        return label_table(part_names, "part_names"), "part_names", []
    looked = table_candidates(shape_path, labels)
    for p in looked:
        if p.is_file():
            return read_label_table(p), str(p), looked
    return None, "", looked


def _norm(name: str) -> str:
    return " ".join(str(name).replace("_", " ").replace("-", " ").split()).casefold()


def _plural_of(a: str, b: str) -> bool:
    """Is ``a`` a plural of ``b`` (leg/legs, bench/benches, body/bodies, shelf/shelves)?"""
    return bool(b) and (a in (b + "s", b + "es")
                        or (b.endswith("y") and a == b[:-1] + "ies")
                        or (b.endswith("f") and a == b[:-1] + "ves"))


def _matching(name: str, table: Mapping[int, str]) -> list[int]:
    q = _norm(name)
    exact = [k for k, v in table.items() if _norm(v) == q]
    if exact:
        return sorted(exact)
    return sorted(k for k, v in table.items()
                  if _plural_of(q, _norm(v)) or _plural_of(_norm(v), q))


def _known(table: Mapping[int, str]) -> str:
    return ", ".join(f"{v} ({k})" for k, v in sorted(table.items()))


def resolve_part(part, *, shape_path=None, labels=None, part_names=None
                 ) -> tuple[list[int], str | None]:
    """The label(s) a part stands for, and its name: ``([labels], name or None)`` (the
    name as the table spells it; None for a number).

    A number (int, or a string of digits such as the command line's ``"3"``) is the label
    itself (no table is read); a name is looked up in the label table
    (:func:`find_label_table`; several labels with the name are all returned).

    Raises
    ------
    InputError
        An unknown name (the message lists the known ones), a name without a label table
        (the message says where one was looked for and how to give one), a malformed table.
    """
    num = _as_label(part)
    if num is not None:
        return [num], None
    if not isinstance(part, str) or not part.strip():
        raise InputError(f"part must be a part label (integer) or a part name, got {part!r}")
    name = part.strip()
    table, where, looked = find_label_table(shape_path=shape_path, labels=labels,
                                            part_names=part_names)
    if table is None:
        places = ", ".join(str(p) for p in looked) or "nowhere (no labels file or shape path)"
        raise InputError(
            f"part {name!r} is a name, but there is no label table to look it up in "
            f"(looked for {places}); give one with --part-names FILE (part_names= in "
            f"Python; {_FORMAT}) or give the part's number")
    found = _matching(name, table)
    if not found:
        raise InputError(f"part {name!r}: no part of that name in {where}; known names: "
                         f"{_known(table)}")
    return found, table[found[0]]


def vote_part_names(parts: Iterable, truth: Iterable, areas: Iterable,
                    table: Mapping[int, str]) -> dict[int, str]:
    """Name found parts by an area-weighted majority vote of ground-truth names.

    Parameters
    ----------
    parts, truth, areas : iterables of arrays, one triple per shape
        The found part of every face (-1: none), its ground-truth label and its area.
    table : {label: name}
        Ground-truth labels missing from the table vote for "no name".

    Returns
    -------
    dict
        ``{part: name}`` for every part that wins a named vote (ties: the first name in
        sorted order); parts on no face, or mostly on unnamed labels, are left out.
    """
    votes: dict[int, dict[str | None, float]] = {}
    for p, t, a in zip(parts, truth, areas, strict=True):
        p = np.asarray(p, dtype=np.int64).ravel()
        t = np.asarray(t, dtype=np.int64).ravel()
        a = np.asarray(a, dtype=float).ravel()
        if not p.size == t.size == a.size:
            raise InputError(f"vote_part_names: {p.size} parts, {t.size} truth labels and "
                             f"{a.size} areas")
        keep = (p >= 0) & (t >= 0)
        if not keep.any():
            continue
        pairs, inv = np.unique(np.column_stack([p[keep], t[keep]]), axis=0,
                               return_inverse=True)
        weight = np.bincount(inv.ravel(), weights=a[keep], minlength=len(pairs))
        for (k, lab), w in zip(pairs.tolist(), weight.tolist(), strict=True):
            box = votes.setdefault(int(k), {})
            nm = table.get(int(lab))
            box[nm] = box.get(nm, 0.0) + float(w)
    out: dict[int, str] = {}
    for k, box in votes.items():
        name, w = min(box.items(), key=lambda kv: (-kv[1], kv[0] is None, kv[0] or ""))
        if name is not None and w > 0:
            out[k] = name
    return dict(sorted(out.items()))
