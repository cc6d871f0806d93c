"""Small dense linear algebra for the filters' hot loop, for one run or a batch of runs.

Every function takes arrays of one run (a matrix ``(m, m)``, a vector ``(m,)``) or of a batch
of N independent runs along a leading axis (``(N, m, m)``, ``(N, m)``), and does the same
arithmetic on each run. One run goes through ``np.dot`` and LAPACK directly: on the 5 x 5 ...
17 x 17 matrices of the filters the cost is the call overhead, which ``np.matmul`` and
``np.linalg.solve`` have several times over (~8-14 us a solve here against ~2 us for ``dgesv``,
the same LU with partial pivoting). A batch goes through the stacked ``np.matmul`` and
``np.linalg.solve``, whose overhead is paid once for all N runs. Both raise numpy's
``LinAlgError`` on a singular matrix.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.linalg.lapack import dgesv as _dgesv

__all__ = ["JosephWork", "inv", "joseph_update", "mm", "mv", "solve", "tr"]

Array = NDArray[np.float64]
_EYES: dict[int, Array] = {}


def mm(a: Array, b: Array, out: Array) -> Array:
    """The matrix product a b into ``out``, of one run (2-D) or of a batch (3-D, stacked)."""
    if a.ndim <= 2 and b.ndim <= 2:
        return np.dot(a, b, out=out)
    return np.matmul(a, b, out=out)


def mv(a: Array, x: Array, out: Array) -> Array:
    """The matrix-vector product a x into ``out``: ``(m, k) @ (k,)`` or ``(N, m, k) @ (N, k)``."""
    if a.ndim == 2 and x.ndim == 1:
        return np.dot(a, x, out=out)
    return np.matvec(a, x, out=out)


def tr(a: Array) -> Array:
    """The transpose of a matrix, or of each matrix of a batch (a view)."""
    return a.T if a.ndim == 2 else a.swapaxes(-1, -2)


def solve(a: Array, b: Array) -> Array:
    """x with a x = b (``a`` square, ``b`` a matrix of right-hand sides; or a vector, one run
    only), for one run or a batch (``a`` (N, m, m), ``b`` (N, m, k))."""
    if a.ndim == 2:
        _lu, _piv, x, info = _dgesv(a, b)
        if info != 0:
            raise np.linalg.LinAlgError(f"singular matrix (LAPACK dgesv info {info})")
        return x
    return np.linalg.solve(a, b)


def inv(a: Array) -> Array:
    """a^-1 of a square matrix, or of each of a batch."""
    n = a.shape[-1]
    eye = _EYES.get(n)
    if eye is None:
        eye = _EYES[n] = np.eye(n)
    if a.ndim == 2:
        return solve(a, eye)
    return np.linalg.inv(a)


class JosephWork:
    """Preallocated work arrays of :func:`joseph_update` for an n-state, p-output filter
    (``lead``: the batch's leading shape, () for one run)."""

    __slots__ = ("a", "eye", "ikh", "kr", "krk")

    def __init__(self, n: int, p: int, lead: tuple[int, ...] = ()) -> None:
        self.eye = np.eye(n)
        self.ikh = np.zeros((*lead, n, n))
        self.a = np.zeros((*lead, n, n))
        self.kr = np.zeros((*lead, n, p))
        self.krk = np.zeros((*lead, n, n))


def joseph_update(p_out: Array, p_pred: Array, gain: Array, h: Array, r: Array,
                  w: JosephWork) -> Array:
    """The covariance update in Joseph form, P = (I - K H) P_pred (I - K H)^T + K R K^T (it
    keeps P symmetric and positive definite), written into ``p_out`` with no allocation; one
    run or a batch (``h`` and ``r`` per run or shared)."""
    mm(gain, h, out=w.ikh)
    np.subtract(w.eye, w.ikh, out=w.ikh)
    mm(w.ikh, p_pred, out=w.a)
    mm(w.a, tr(w.ikh), out=p_out)
    mm(gain, r, out=w.kr)
    mm(w.kr, tr(gain), out=w.krk)
    np.add(p_out, w.krk, out=p_out)
    return p_out
