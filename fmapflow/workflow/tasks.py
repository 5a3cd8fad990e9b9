"""The tasks of a run: plain functions of (store path, indices, configuration).

Each runs in a Dask worker (or in the driver's process for a run without a cluster), reads
what it needs from the store and the input meshes, writes only inside its own store node
(:mod:`fmapflow.workflow.schema`) and returns a small JSON-able summary.  A task whose node
is already finished and verified returns at once with ``status="skipped"``: rerunning a
crashed run recomputes only what is missing or damaged.

Stages (paper 3.2), one module each: ``scan_batch`` (load, validate, D2),
``score_edges_task`` (match scores of the grouping graph, :mod:`~fmapflow.workflow.scores`) and
``solve_shape_group`` (bases, samples, pairwise correspondences, (7), (8) on a level-1
group) in :mod:`~fmapflow.workflow.level1`; ``interlatent_task`` ((12) for the latent
spaces of one group's member against its neighbours) and ``solve_latent_group`` ((7), (8)
on latent spaces) in :mod:`~fmapflow.workflow.upper`; ``compose_batch`` ((10)) in
:mod:`~fmapflow.workflow.compose`.
"""

from .compose import compose_batch, composed_maps
from .level1 import probe_task, scan_batch, solve_shape_group
from .scores import score_edges_task
from .upper import init_tasks, interlatent_task, keep_member_spaces, solve_latent_group

__all__ = [
    "compose_batch",
    "composed_maps",
    "init_tasks",
    "probe_task",
    "interlatent_task",
    "keep_member_spaces",
    "scan_batch",
    "score_edges_task",
    "solve_latent_group",
    "solve_shape_group",
]
