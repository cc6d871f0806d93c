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

__all__ = ["JosephWork", "inv", "joseph_update", "solve"]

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


class JosephWork:
    """Preallocated work arrays of :func:`joseph_update` for an n-state, p-output filter."""

    __slots__ = ("a", "eye", "ikh", "kr", "krk")

    def __init__(self, n: int, p: int) -> None:
        self.eye = np.eye(n)
        self.ikh = np.zeros((n, n))
        self.a = np.zeros((n, n))
        self.kr = np.zeros((n, p))
        self.krk = np.zeros((n, n))


def joseph_update(p_out: Array, p_pred: Array, gain: Array, h: Array, r: Array,
                  w: JosephWork) -> Array:
    """The covariance update in Joseph form, P = (I - K H) P_pred (I - K H)^T + K R K^T (it
    keeps P symmetric and positive definite), written into ``p_out`` with no allocation."""
    dot = np.dot
    dot(gain, h, out=w.ikh)
    np.subtract(w.eye, w.ikh, out=w.ikh)
    dot(w.ikh, p_pred, out=w.a)
    dot(w.a, w.ikh.T, out=p_out)
    dot(gain, r, out=w.kr)
    dot(w.kr, gain.T, out=w.krk)
    np.add(p_out, w.krk, out=p_out)
    return p_out
