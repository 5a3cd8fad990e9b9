"""The package's layering stays true: every module imports only from its own layer or below.

geometry -> maps -> network -> config -> workflow -> apps -> synth -> demos -> cli; the base
modules (errors, log, conventions, io, locations) are below everything and ``evaluation`` (metrics,
loaders, plots) sits beside the workflow.  The package root (``fmapflow/__init__.py``, the
public API) may import anything.  Also: function-local imports only for heavy optional
back-ends, no module over ~700 lines, and no import cycle between sub-packages.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "fmapflow"

#: Rank of each top-level module or sub-package: a module may import ranks <= its own.
LAYERS = {
    "errors": 0, "log": 0, "conventions": 0, "io": 0, "locations": 0,
    "geometry": 1,
    "maps": 2,
    "network": 3,
    "config": 4,
    "evaluation": 5,
    "workflow": 6,
    "apps": 7,
    "synth": 8,
    "demos": 9,
    "cli": 10,
}

#: Modules that may be imported inside a function: optional or heavy back-ends only.
LOCAL_IMPORT_OK = {"cvxpy", "maxflow", "dask_jobqueue", "dask_kubernetes", "potpourri3d"}

MAX_LINES = 720


def _modules():
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        yield path, ".".join(parts)


def _layer(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None


def _imports(path: Path, module: str):
    """(target module, line, inside a function) of every fmapflow import of a file."""
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    tree = ast.parse(path.read_text(), filename=str(path))
    in_function = set()
    for fn in ast.walk(tree):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            in_function.update(id(n) for n in ast.walk(fn))
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                targets = [".".join(base + ([node.module] if node.module else []))]
            else:
                targets = [node.module or ""]
        elif isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        else:
            continue
        for t in targets:
            yield t, node.lineno, id(node) in in_function


def test_every_module_has_a_layer():
    missing = sorted({_layer(m) for _, m in _modules()} - set(LAYERS) - {None})
    assert not missing, f"add these to LAYERS in tests/test_layers.py: {missing}"


def test_no_upward_import():
    bad = []
    for path, module in _modules():
        src = _layer(module)
        if src is None:  # the package root: the public API imports from every layer
            continue
        for target, line, _ in _imports(path, module):
            if not target.startswith("fmapflow"):
                continue
            dst = _layer(target)
            if dst is None:
                if target == "fmapflow" and src != "cli":
                    bad.append(f"{path.name}:{line} imports the package root")
                continue
            if LAYERS[dst] > LAYERS[src]:
                bad.append(f"{module}:{line} ({src}, layer {LAYERS[src]}) imports {target} "
                           f"({dst}, layer {LAYERS[dst]})")
    assert not bad, "upward imports:\n" + "\n".join(bad)


def test_function_local_imports_are_for_optional_back_ends_only():
    bad = []
    for path, module in _modules():
        for target, line, local in _imports(path, module):
            if local and target.split(".")[0] not in LOCAL_IMPORT_OK:
                bad.append(f"{module}:{line} imports {target} inside a function")
    assert not bad, "\n".join(bad)


def test_modules_stay_small():
    big = {m: n for path, m in _modules()
           if (n := len(path.read_text().splitlines())) > MAX_LINES}
    assert not big, f"modules over {MAX_LINES} lines: {big}"


@pytest.mark.parametrize("probe", ["upward", "local"])
def test_the_checks_can_fail(tmp_path, probe, monkeypatch):
    """The checks above see a planted violation (so they are not vacuous)."""
    pkg = tmp_path / "fmapflow"
    (pkg / "geometry").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "geometry" / "__init__.py").write_text("")
    body = ("from ..workflow import run\n" if probe == "upward"
            else "def f():\n    import numpy\n")
    (pkg / "geometry" / "bad.py").write_text(body)
    monkeypatch.setattr(sys.modules[__name__], "ROOT", pkg)
    test = test_no_upward_import if probe == "upward" else \
        test_function_local_imports_are_for_optional_back_ends_only
    with pytest.raises(AssertionError):
        test()
