"""Shared small fixtures: meshes built with trimesh, and a helper to write OFF files."""

from __future__ import annotations

import os

# Single-threaded BLAS: on a shared 2-core box, threaded OpenBLAS makes the many small
# linear-algebra calls of the tests far slower.  Must run before numpy is imported.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import trimesh  # noqa: E402

from fmapflow.geometry import Shape, shape_from_arrays  # noqa: E402


def _write_off(path: Path, vertices, faces, *, header: str = "OFF", edges: int = 0) -> Path:
    """Write a (possibly deliberately broken) ASCII OFF file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [header, f"{len(vertices)} {len(faces)} {edges}"]
    lines += [" ".join(str(x) for x in v) for v in vertices]
    lines += [" ".join(str(int(i)) for i in [len(f), *f]) for f in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


def _box_soup_mesh() -> trimesh.Trimesh:
    """A chair-like polygon soup: seat, four legs poking through it, a back, a loose box."""
    parts = []

    def box(extents, center):
        b = trimesh.creation.box(extents=extents)
        b.apply_translation(center)
        parts.append(b)

    box((1.0, 1.0, 0.1), (0.0, 0.0, 0.5))  # seat
    for x in (-0.42, 0.42):
        for y in (-0.42, 0.42):
            box((0.08, 0.08, 0.6), (x, y, 0.25))  # legs intersect the seat
    box((1.0, 0.08, 0.8), (0.0, 0.46, 0.95))  # back, intersecting the seat
    box((0.2, 0.2, 0.2), (0.0, -1.0, 1.2))  # a disjoint part
    return trimesh.util.concatenate(parts)


@pytest.fixture(scope="session")
def write_off():
    """``write_off(path, vertices, faces, *, header="OFF", edges=0) -> path``."""
    return _write_off


@pytest.fixture(scope="session")
def icosphere3() -> Shape:
    m = trimesh.creation.icosphere(subdivisions=3)
    return shape_from_arrays(m.vertices, m.faces, shape_id="ico3")


@pytest.fixture(scope="session")
def icosphere4() -> Shape:
    m = trimesh.creation.icosphere(subdivisions=4)
    return shape_from_arrays(m.vertices, m.faces, shape_id="ico4")


@pytest.fixture(scope="session")
def torus() -> Shape:
    m = trimesh.creation.torus(
        major_radius=1.0, minor_radius=0.35, major_sections=48, minor_sections=24
    )
    return shape_from_arrays(m.vertices, m.faces, shape_id="torus")


@pytest.fixture(scope="session")
def box_soup() -> Shape:
    m = _box_soup_mesh()
    return shape_from_arrays(m.vertices, m.faces, shape_id="soup")


@pytest.fixture(scope="session")
def long_box() -> Shape:
    m = trimesh.creation.box(extents=(4.0, 0.3, 0.3))
    m = trimesh.remesh.subdivide_to_size(m.vertices, m.faces, max_edge=0.2)
    return shape_from_arrays(m[0], m[1], shape_id="long_box")


@pytest.fixture
def tetra_arrays() -> tuple[np.ndarray, np.ndarray]:
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    return v, f
