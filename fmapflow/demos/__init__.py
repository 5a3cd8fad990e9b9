"""Demonstrations and their scoring, above the workflow: generated collections in, figures out.

``fmapflow demo`` runs :func:`run_main_demo` (a generated chair collection through the
multi-level workflow on a ``LocalCluster``, scored against the generator's ground truth);
``fmapflow demo --oracle`` runs :func:`run_demo` (the single-level solver alone on the
generator's correspondences with planted outliers).  :func:`score_generated` scores any
finished run of a generated collection, through the public store API only.
"""

from .main import run_main_demo
from .oracle import prepare_shapes, run_demo
from .score import CURVE_THRESHOLDS, score_generated

__all__ = ["CURVE_THRESHOLDS", "prepare_shapes", "run_demo", "run_main_demo", "score_generated"]
