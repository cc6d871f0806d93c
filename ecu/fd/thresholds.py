"""Decision thresholds from chi-square quantiles (paper Remark 2) or set directly.

Under H0 (no fault) and a consistent filter:

- d_beta (Eq. 27) and d_tau (Eq. 63) sum L squared normalised estimates: chi2 with L dof;
- the GLR ratio l_i (Eq. 49) of one hypothesised onset is chi2 with 1 dof; the ECU takes the
  maximum over L + 1 onsets and 6 hypotheses, so the significance is split (Bonferroni);
- the innovation statistic of Eq. 48 sums L + 1 normalised p-vectors: chi2 with p (L + 1) dof.

The threshold is ``chi2.ppf(1 - alpha, dof)`` unless the config sets it directly (the paper
used 1000 for all). Successive window sums overlap, so the per-tick false-alarm rate is not
alpha: docs/fd.md reports the empirical rates over 50 seeds x 30 s.
"""

from __future__ import annotations

from scipy.stats import chi2

from ecu.config import EcuConfig

__all__ = ["chi2_threshold", "resolved_thresholds"]

#: GLR hypotheses: the actuator and five sensors
GLR_HYPOTHESES = 6


def chi2_threshold(alpha: float | None, dof: int, direct: float | None) -> float:
    """``direct`` if given, else the (1 - alpha) quantile of chi2(dof)."""
    if direct is not None:
        return float(direct)
    if alpha is None:
        raise ValueError("either a significance level alpha or a threshold must be configured")
    return float(chi2.ppf(1.0 - alpha, dof))


def resolved_thresholds(config: EcuConfig) -> dict[str, float]:
    """Thresholds in force: keys ``actuator`` (d_beta), ``glr`` (l_i), ``pam`` (d_tau),
    ``innovation`` (Eq. 48)."""
    config = config.resolved()
    a, g, p = config.actuator_fd, config.glr, config.pam
    n_onsets = g.window + 1
    glr_alpha = None if g.alpha is None else g.alpha / (n_onsets * GLR_HYPOTHESES)
    return {
        "actuator": chi2_threshold(a.alpha, a.window, a.threshold),
        "glr": chi2_threshold(glr_alpha, 1, g.threshold),
        "pam": chi2_threshold(p.alpha, p.window, p.threshold),
        "innovation": chi2_threshold(g.alpha, 5 * n_onsets, None),
    }
