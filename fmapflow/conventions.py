"""The conventions of fmapflow, defined once.

Map direction
    ``X_ij`` is the functional map from shape *i* to shape *j*: it takes coefficient vectors
    on F_i (length K_i) to coefficient vectors on F_j (length K_j), so ``X_ij`` has shape
    ``(K_j, K_i)``.  A pair row ``(i, j)`` in a ``pairs`` array always means "i -> j".

Functional correspondences
    For the pair (i, j), ``C_ij`` is ``(K_i, m)`` and ``D_ij`` is ``(K_j, m)``; column k of C
    on shape i corresponds to column k of D on shape j, so ideally ``X_ij @ C_ij == D_ij``
    (paper eq. 1).

Block matrix (paper eq. 6)
    The network matrix X stacks the maps in blocks: block *row j*, block *column i* holds
    ``X_ij``.  Then X = [Y_1^+; ...; Y_N^+] [Y_1 ... Y_N] gives block (j, i) = Y_j^+ Y_i.
    Internally every shape is padded to ``K = max(K_i)`` so blocks are equal-size; the padded
    rows/columns are kept at zero.

Latent maps
    ``Y_i`` is ``(L, K_i)`` (F_i -> latent space), ``Y_i^+`` is ``(K_i, L)``.  Stacked arrays
    are ``Y`` of shape ``(N, L, K)`` and ``Y_pinv`` of shape ``(N, K, L)``.

Shape ids
    Stable strings: a file's name without extension (``DIR/12.off`` -> ``"12"``); for the
    SHREC'07 layout ``<class>/<id>/mesh.off`` the id is ``"<id>"``.  Shape *indices* 0..N-1
    are positions in the id list sorted by :func:`sort_shape_ids`: numerically when every
    id is a non-negative integer ("2" before "10"), as strings otherwise.
"""

from __future__ import annotations

__all__ = ["sort_shape_ids"]


def sort_shape_ids(ids) -> list[str]:
    """Shape ids in collection order: numeric if every id is an integer, else string order."""
    ids = [str(i) for i in ids]
    if ids and all(i.isdigit() for i in ids):
        return sorted(ids, key=lambda i: (int(i), i))
    return sorted(ids)
