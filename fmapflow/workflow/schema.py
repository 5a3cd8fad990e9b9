"""The layout of a run store, defined once: node paths, array names, dimensions, dtypes.

Layout (Zarr v3 directory store; ``N`` shapes, ``K`` basis size, ``m`` samples)::

    STORE.zarr/
      zarr.json                 root attrs "fmapflow": format, format_version, config,
                                versions, inputs (ids and paths), failures, the hierarchy
      shapes/                   d2 (N, 64), n_vertices (N,), manifold (N,),     [driver]
                                grouping_edges (E, 2), grouping_costs (E,)
      levels/1/<g>/             one level-1 group of shapes                  [task solve-1-g]
      levels/<l>/<G>/           an upper-level group (latent spaces of level l-1)
          init/<k>/             maps (12) of edges {k, l}, l > k, both ways  [task init-l-G-k]
      network/<b>/              composed maps (10) of a batch of shapes      [task compose-b]

The arrays of each node are listed in :data:`SHAPES`, :data:`LEVEL1`, :data:`INIT`,
:data:`UPPER` and :data:`NETWORK` (name, dimension names, dtype, meaning).  Every array
carries its ``dimension_names``, so ``xarray.open_zarr(STORE, group="levels/1/0",
consolidated=False)`` reads a node as a Dataset.  Each task node ends with a completion
marker ``_done`` (:mod:`fmapflow.workflow.store`).

Versions: 1 (no ``mass``, no dimension names) is still read; 2 is written.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "APP_CACHE",
    "FORMAT",
    "FORMAT_VERSION",
    "INIT",
    "LEVEL1",
    "NETWORK",
    "READABLE_VERSIONS",
    "SHAPES",
    "UPPER",
    "ArraySpec",
    "NodeSpec",
    "init_path",
    "level_path",
    "network_path",
]

FORMAT = "fmapflow-run-store"
FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)


@dataclass(frozen=True)
class ArraySpec:
    """One array of a node: its name, dimension names, dtype kind and meaning."""

    name: str
    dims: tuple[str, ...]
    dtype: str  # a numpy dtype, or "numeric" for arrays whose dtype the producer picks
    doc: str


@dataclass(frozen=True)
class NodeSpec:
    """The arrays of one kind of store node.

    ``prefix`` names a family of extra arrays (e.g. a matcher's per-shape data,
    ``rep_rigid_*``) whose shapes the producer decides; their dimensions are named
    ``<array>_<axis>``.
    """

    kind: str
    arrays: tuple[ArraySpec, ...]
    prefix: str | None = None
    optional: tuple[str, ...] = ()

    def spec(self, name: str) -> ArraySpec | None:
        for a in self.arrays:
            if a.name == name:
                return a
        return None

    def dimension_names(self, name: str, a: np.ndarray) -> tuple[str, ...]:
        """Dimension names of array ``name`` (checked against its spec)."""
        spec = self.spec(name)
        if spec is None:
            if self.prefix is None or not name.startswith(self.prefix):
                raise ValueError(f"{self.kind} node: no array {name!r} in the store schema")
            return tuple(f"{name}_{k}" for k in range(a.ndim))
        if a.ndim != len(spec.dims):
            raise ValueError(f"{self.kind}/{name}: {a.ndim} dimensions, the schema has "
                             f"{len(spec.dims)} {spec.dims}")
        if spec.dtype != "numeric" and a.dtype != np.dtype(spec.dtype):
            raise ValueError(f"{self.kind}/{name}: dtype {a.dtype}, the schema has {spec.dtype}")
        return spec.dims

    def check_complete(self, names) -> None:
        missing = [a.name for a in self.arrays
                   if a.name not in names and a.name not in self.optional]
        if missing:
            raise ValueError(f"{self.kind} node: missing arrays {missing}")


SHAPES = NodeSpec("shapes", (
    ArraySpec("d2", ("shape", "d2_bin"), "float64", "D2 shape descriptors (paper 3.2)"),
    ArraySpec("n_vertices", ("shape",), "int64", "vertices of each cleaned mesh"),
    ArraySpec("manifold", ("shape",), "int8", "1 = single-component manifold mesh"),
    ArraySpec("grouping_edges", ("grouping_pair", "end"), "int64",
              "shape pairs of the level-1 grouping graph (i < j)"),
    ArraySpec("grouping_costs", ("grouping_pair",), "float64",
              "their match scores (rigid alignment residual) for region growing"),
), optional=("grouping_edges", "grouping_costs"))

LEVEL1 = NodeSpec("level-1 group", (
    ArraySpec("members", ("member",), "int64", "shape indices"),
    ArraySpec("samples", ("member", "sample"), "int64", "farthest-point sample vertices"),
    ArraySpec("evals", ("member", "eigen"), "float64", "Laplacian eigenvalues (unit area)"),
    ArraySpec("evecs", ("vertex", "eigen"), "float32",
              "basis at the vertices of every member, stacked (rows: offsets)"),
    ArraySpec("mass", ("vertex",), "float64",
              "lumped vertex mass, summing to 1 per member (the basis's own, or the "
              "lumped vertex areas for a kNN basis on surface samples)"),
    ArraySpec("offsets", ("member_bound",), "int64", "row offsets of each member in evecs"),
    ArraySpec("vertex_ids", ("vertex",), "int64", "file vertex id of every evecs row"),
    ArraySpec("Y", ("member", "latent", "eigen"), "float64", "latent maps Y_{i,g} (8)"),
    ArraySpec("Y_pinv", ("member", "eigen", "latent"), "float64", "their pseudo-inverses"),
    ArraySpec("Y_solved", ("member", "solved_latent", "basis_eigen"), "float64",
              "latent maps (8) before a refinement without orthogonal bases, at "
              "basis_size"),
    ArraySpec("Y_pinv_solved", ("member", "basis_eigen", "solved_latent"), "float64",
              "their pseudo-inverses"),
    ArraySpec("reps", ("rep",), "int64", "member positions sampled by (12)"),
    ArraySpec("rep_vertices", ("rep_vertex", "xyz"), "float64", "their cleaned meshes"),
    ArraySpec("rep_faces", ("rep_face", "corner"), "int64", "their faces"),
    ArraySpec("rep_offsets", ("rep_bound", "vertex_face"), "int64",
              "vertex and face offsets of each representative"),
), prefix="rep_", optional=("mass", "Y_solved", "Y_pinv_solved"))

INIT = NodeSpec("inter-latent maps", (
    ArraySpec("edges", ("edge", "end"), "int64", "member positions (k, l) of each map"),
    ArraySpec("X", ("edge", "latent_to", "latent_from"), "float64",
              "initial maps (12) between latent spaces, zero-padded to the largest"),
))

UPPER = NodeSpec("upper-level group", (
    ArraySpec("members", ("member",), "int64", "group indices of the level below"),
    ArraySpec("Y", ("member", "latent", "member_latent"), "float64", "Ybar_{k,G}"),
    ArraySpec("Y_pinv", ("member", "member_latent", "latent"), "float64",
              "their pseudo-inverses"),
))

NETWORK = NodeSpec("network batch", (
    ArraySpec("members", ("shape",), "int64", "shape indices"),
    ArraySpec("Y", ("shape", "latent", "eigen"), "float64",
              "composed latent maps (10) in the unified latent space"),
    ArraySpec("Y_pinv", ("shape", "eigen", "latent"), "float64", "their pseudo-inverses"),
))


#: Derived arrays the apps keep in the store (``apps/<name>``, e.g. measures of (18)-(20)).
APP_CACHE = NodeSpec("app cache", (), prefix="")


def level_path(level: int, group: int) -> str:
    """Node of group ``group`` of level ``level`` (1 = groups of shapes)."""
    return f"levels/{level}/{group}"


def init_path(level: int, group: int, member: int) -> str:
    """Node of the inter-latent maps (12) of member ``member`` of an upper-level group."""
    return f"levels/{level}/{group}/init/{member}"


def network_path(batch: int) -> str:
    """Node of composition batch ``batch``."""
    return f"network/{batch}"
