"""Global shape descriptors: D2 shape distributions (Osada et al. 2002)."""

from __future__ import annotations

import numpy as np

from .mesh import Shape
from .sampling import surface_sample

__all__ = ["D2_RANGE", "d2_descriptor"]

#: Upper end of the D2 histogram, in units of the mean pair distance.  For a segment the
#: largest distance is 3x the mean, so shapes that are not extreme fit; farther pairs are
#: counted in the last bin.
D2_RANGE = 3.0


def d2_descriptor(
    shape: Shape, *, n_pairs: int = 131_072, bins: int = 64, seed: int = 0
) -> np.ndarray:
    """D2 shape distribution: histogram of distances between random surface point pairs.

    Both points of a pair are uniform (area-weighted) surface samples.  Distances are divided
    by their mean, which makes the descriptor invariant to uniform scaling (and, being built
    from distances, to rigid motions) and, unlike dividing by sqrt(area), insensitive to
    duplicated or hidden interior faces of polygon soups.  The histogram has ``bins`` equal
    bins over ``[0, D2_RANGE]`` mean distances (larger ratios go into the last bin) and sums
    to 1.

    Parameters
    ----------
    shape : Shape
    n_pairs : int
        Number of point pairs (the L1 sampling noise is about ``sqrt(bins / n_pairs)``).
    bins : int
    seed : int
        The result is a deterministic function of the shape and the seed.

    Returns
    -------
    ndarray, shape (bins,)
    """
    points, _, _ = surface_sample(shape, 2 * n_pairs, seed=seed)
    d = np.linalg.norm(points[:n_pairs] - points[n_pairs:], axis=1)
    mean = d.mean()
    r = d / mean if mean > 0 else d
    hist, _ = np.histogram(np.minimum(r, D2_RANGE), bins=bins, range=(0.0, D2_RANGE))
    return hist / hist.sum()
