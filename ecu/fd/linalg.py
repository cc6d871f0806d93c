"""Small dense linear algebra for the filters' hot loop: LAPACK called directly.

On the 5 x 5 innovation covariances of the filters the cost of ``np.linalg.solve`` and
``np.linalg.inv`` is their wrapper (type dispatch, error-state handling: ~8-14 us a call here),
not the arithmetic. :func:`solve` and :func:`inv` run the same LAPACK routine those wrappers run
(``dgesv``: LU with partial pivoting; the inverse as the solve against the identity) in ~2 us
and raise numpy's ``LinAlgError`` on a singular matrix, as they do.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.linalg.lapack import dgesv as _dgesv

__all__ = ["inv", "solve"]

Array = NDArray[np.float64]
_EYES: dict[int, Array] = {}


def solve(a: Array, b: Array) -> Array:
    """x with a x = b (``a`` square, ``b`` a vector or a matrix of right-hand sides)."""
    _lu, _piv, x, info = _dgesv(a, b)
    if info != 0:
        raise np.linalg.LinAlgError(f"singular matrix (LAPACK dgesv info {info})")
    return x


def inv(a: Array) -> Array:
    """a^-1 of a square matrix."""
    n = a.shape[0]
    eye = _EYES.get(n)
    if eye is None:
        eye = _EYES[n] = np.eye(n)
    return solve(a, eye)
