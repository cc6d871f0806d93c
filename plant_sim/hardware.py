"""What sits between the engine and the wire on a real rig: the fuel system downstream of the
metering valve, the sensors' own dynamics, and the faults of valve and sensors beyond the
paper's loss and bias. One implementation for N runs along a leading axis (the linear batch
steps N runs, the CLM core one); pure, no I/O, no clock, no randomness of its own.

* :class:`~turbojet_shared.dynamics.FuelSystem` -- the metered fuel reaches the burner through a transport delay
  (``delay_s``: pipes and manifold) and a first-order lag (``lag_s``: the metering unit's and
  manifold's dynamics). The plant's input over [k, k+1) is the *mean* of the burner fuel over
  that interval (the CLM and the linear model hold the fuel constant over a sample), computed
  exactly for a piecewise-constant valve position. 0 and 0: the burner gets the valve's fuel
  (the paper's "ignoring a time lag between the actuator and the fuel system", Sec. 2.2).
  The ECU's on-board model runs the same equations with its own data (shared code, as the
  model data are shared).
* :class:`SensorChain` -- first-order sensor dynamics per channel (an EGT thermocouple's
  0.3-2 s, a pressure transducer's milliseconds), then the sensor faults: gain, stuck (frozen
  at the reading of the onset), extra noise; the bias and the nominal noise are the plant's
  own (paper Eq. 40).
* :func:`valve` -- the valve faults: stuck (holds its position), rate-limited.

docs/plant.md ("Hardware dynamics and wear") gives the defaults and their sources.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from turbojet_shared.dynamics import FuelSystem

__all__ = ["FuelSystem", "SensorChain", "valve"]

Array = NDArray[np.float64]


def valve(cmd: Array, applied: Array, stuck: NDArray[np.bool_], rate: Array, ts: float,
          out: Array) -> Array:
    """The valve faults on the limited command ``cmd`` (N,), from the last position
    ``applied``: a stuck valve holds ``applied``; a rate-limited one moves at most
    ``rate`` x ts (``inf``: no limit)."""
    np.clip(cmd, applied - rate * ts, applied + rate * ts, out=out)
    if np.count_nonzero(stuck):
        out[stuck] = applied[stuck]
    return out


class SensorChain:
    """First-order sensor dynamics (time constants ``lags`` (p,), s; 0: ideal) and the sensor
    faults beyond bias, for ``n`` runs.

    The lag is discretised on the 100 Hz samples of the true value (s[k] = a s[k-1] +
    (1 - a) y[k], a = exp(-Ts / tau)). The fault levels are the plant's (:meth:`faults`).
    """

    def __init__(self, n: int, ts: float, lags: Array | list[float]) -> None:
        lags = np.asarray(lags, dtype=float)
        if not (np.all(np.isfinite(lags)) and np.all(lags >= 0.0)):
            raise ValueError(f"sensor time constants must be finite and >= 0 s, got {lags}")
        p = lags.size
        self.lags = lags
        self._lagged = np.flatnonzero(lags > 0.0)
        self._a = np.exp(-ts / lags[self._lagged]) if self._lagged.size else np.zeros(0)
        self._s = np.zeros((n, self._lagged.size))
        self._frozen = np.zeros((n, p))
        self._was = np.zeros((n, p), dtype=bool)
        self._started = False

    @property
    def dynamic(self) -> bool:
        """Any sensor with dynamics of its own."""
        return bool(self._lagged.size)

    @property
    def stuck_before(self) -> bool:
        """Some reading was stuck at the last sample (a release needs one more call)."""
        return bool(np.count_nonzero(self._was))

    def lag(self, y: Array) -> Array:
        """The sensors' view of the true values ``y`` (N, p), in place (the first call sets
        the lags' steady state)."""
        if not self._lagged.size:
            return y
        cols = y[:, self._lagged]
        if not self._started:
            self._s[:] = cols
            self._started = True
        else:
            self._s *= self._a
            self._s += (1.0 - self._a) * cols
        y[:, self._lagged] = self._s
        return y

    def reset(self) -> None:
        self._started = False
        self._was[:] = False

    def faults(self, y: Array, gain: Array, stuck: NDArray[np.bool_], extra: Array,
               y_abs: Array, noise: Array, v_std: Array, y_nom: Array) -> None:
        """Gain, extra noise and stuck readings on ``y`` (N, p) in place, at the levels
        ``gain`` (reading = (1 + gain) x true), ``stuck`` (frozen at the reading of the first
        stuck sample) and ``extra`` (extra noise std, fraction of nominal), each (N, p).
        ``y_abs``: the absolute reading the gain multiplies; ``noise``: this sample's standard
        normal draws (the nominal noise's: the total std is sqrt(v_std^2 + (extra y_nom)^2));
        ``v_std``: the nominal noise std; ``y_nom``: nominal values."""
        if np.count_nonzero(gain):
            y += gain * y_abs
        if np.count_nonzero(extra):
            y += noise * (np.sqrt(v_std * v_std + (extra * y_nom) ** 2) - v_std)
        if np.count_nonzero(stuck) or np.count_nonzero(self._was):
            start = stuck & ~self._was
            self._frozen[start] = y[start]
            y[stuck] = self._frozen[stuck]
            self._was[:] = stuck
