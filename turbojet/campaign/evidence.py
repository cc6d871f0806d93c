"""The evidence a campaign computes from its rows (summary.json) and its figures.

Definitions (docs/campaigns.md):

- **False-alarm rate** per engine-hour: the false-alarm events of the runs (metrics.json's
  ``false_alarms``: a target named faulty while its true level is zero) over their engine time
  T, with the exact one-sided 95 % Poisson upper bound chi2_0.95(2n + 2) / (2T); for n = 0 that
  is 2.996 / T, the "3/T" rule. Given over all runs, over the fault-free runs only ("nominal"),
  and per grid point.
- **Detection probability** against fault size, per method (the grid's ``sensor_fd``) and
  target: over the fault entries that are a *fresh onset* (the target's level was 0 before,
  ``faults.<j>.from_level``), the fraction detected and isolated as their target, with the
  Clopper-Pearson 95 % interval; sizes are |magnitude|. The **minimum detectable fault** of a
  method and target is the smallest tested size from which on every tested size has
  p >= 0.95 (null if none). Pooled over the other grid keys.
- **Detection delay** distribution of those detections: quantiles p50, p90, p99 and max.
- **J_est** (Table 1): mean and std (ddof 1) over the seeds of ``j_est.<S>`` and ``cfi_kg_s``
  per grid point and scenario; where the paper's scenarios are there, ``table1`` arranges them
  as ``turbojet montecarlo`` does (sensor S on ``paper-sensor-S``, CFI on paper-sensor-RPM).
"""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from turbojet.campaign.spec import CampaignSpec, GridPoint
from turbojet_shared.model import SENSORS

__all__ = ["poisson_upper", "summarize", "write_figures"]

Row = dict[str, Any]
P_DETECT = 0.95
GRID_KEYS = tuple(f"grid.{k}" for k in GridPoint.model_fields)


def poisson_upper(events: int, hours: float, conf: float = 0.95) -> float | None:
    """One-sided upper confidence bound of a Poisson rate (events per hour)."""
    from scipy.stats import chi2

    if hours <= 0:
        return None
    return float(chi2.ppf(conf, 2 * events + 2) / (2.0 * hours))


def clopper_pearson(k: int, n: int, conf: float = 0.95) -> tuple[float, float]:
    from scipy.stats import beta

    a = (1.0 - conf) / 2.0
    lo = 0.0 if k == 0 else float(beta.ppf(a, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1.0 - a, k + 1, n - k))
    return lo, hi


def _label(row: Row) -> str:
    return ",".join(f"{k.removeprefix('grid.')}={row[k]}" for k in GRID_KEYS)


def _rate(rows: list[Row]) -> dict:
    seconds = float(sum(r["engine_time_s"] for r in rows))
    hours = seconds / 3600.0
    n = int(sum(r.get("false_alarms") or 0 for r in rows))
    return {"runs": len(rows), "engine_time_s": round(seconds, 3),
            "engine_hours": round(hours, 6), "events": n,
            "rate_per_hour": None if hours == 0 else n / hours,
            "upper95_per_hour": poisson_upper(n, hours)}


def _fault_entries(row: Row) -> list[dict]:
    return [{k.split(".", 2)[2]: v for k, v in row.items() if k.startswith(f"faults.{j}.")}
            for j in range(int(row.get("faults.n") or 0))]


def _quantiles(x: list[float]) -> dict:
    if not x:
        return {"n": 0}
    a = np.asarray(x, float)
    return {"n": int(a.size), "p50": float(np.quantile(a, 0.5)),
            "p90": float(np.quantile(a, 0.9)), "p99": float(np.quantile(a, 0.99)),
            "max": float(a.max())}


def _detection(rows: list[Row]) -> dict:
    seen: dict[tuple[str, str, float], list[bool]] = defaultdict(list)
    delays: dict[tuple[str, str], list[float]] = defaultdict(list)
    for r in rows:
        for f in _fault_entries(r):
            if f.get("from_level") not in (0, 0.0) or not f.get("magnitude"):
                continue
            key = (r["grid.sensor_fd"], f["target"], round(abs(float(f["magnitude"])), 9))
            hit = bool(f.get("detected")) and f.get("isolated_as") == f["target"]
            seen[key].append(hit)
            if hit and f.get("detection_delay_s") is not None:
                delays[key[:2]].append(float(f["detection_delay_s"]))
    table: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for (method, target, size), hits in sorted(seen.items()):
        k, n = int(sum(hits)), len(hits)
        lo, hi = clopper_pearson(k, n)
        table[method][target].append({"size": size, "n": n, "detected": k, "p": k / n,
                                      "ci95": [lo, hi]})
    out: dict[str, Any] = {"probability": table, "min_detectable": {}, "delay_s": {}}
    for method, targets in table.items():
        out["min_detectable"][method] = {}
        for target, pts in targets.items():
            smallest = None
            for pt in reversed(pts):  # largest size first: walk down while p holds
                if pt["p"] < P_DETECT:
                    break
                smallest = pt["size"]
            out["min_detectable"][method][target] = smallest
    for (method, target), d in sorted(delays.items()):
        out["delay_s"].setdefault(method, {})[target] = _quantiles(d)
    out["delays_raw"] = {f"{m}/{t}": d for (m, t), d in sorted(delays.items())}
    return out


def _mean_std(x: list[float]) -> dict:
    a = np.asarray(x, float)
    return {"mean": float(a.mean()), "std": float(a.std(ddof=1)) if a.size > 1 else 0.0,
            "n": int(a.size)}


def _j_est(rows: list[Row]) -> tuple[dict, dict]:
    groups: dict[tuple[str, str], list[Row]] = defaultdict(list)
    for r in rows:
        groups[(_label(r), r["scenario"])].append(r)
    per: dict[str, dict[str, dict]] = defaultdict(dict)
    for (label, scenario), rs in sorted(groups.items()):
        cols = sorted({k for r in rs for k in r if k.startswith("j_est.") or k == "cfi_kg_s"})
        entry = {}
        for c in cols:
            vals = [r[c] for r in rs if r.get(c) is not None and math.isfinite(r[c])]
            if vals:
                entry[c] = _mean_std(vals)
        if entry:
            per[label][scenario] = entry
    table1: dict[str, dict] = {}
    for label, by_sc in per.items():
        method = dict(x.split("=", 1) for x in label.split(","))["sensor_fd"]
        cells = {}
        for s in SENSORS:
            e = by_sc.get(f"paper-sensor-{s}", {}).get(f"j_est.{s}")
            if e:
                cells[s] = e
        e = by_sc.get("paper-sensor-RPM", {}).get("cfi_kg_s")
        if e:
            cells["CFI"] = e
        if cells:
            rest = label.replace(f"sensor_fd={method}", "sensor_fd=*")
            table1.setdefault(rest, {})[method] = cells
    return dict(per), table1


def summarize(rows: list[Row], spec: CampaignSpec, *, wall_s: float,
              invocations: list[dict] | None = None) -> dict:
    """summary.json of a campaign's rows (see the module docstring)."""
    by_point: dict[str, list[Row]] = defaultdict(list)
    for r in rows:
        by_point[_label(r)].append(r)
    nominal = [r for r in rows if not _fault_entries(r)]
    j_est, table1 = _j_est(rows)
    invocations = invocations or []
    engine_s = float(sum(r["engine_time_s"] for r in rows))
    return {
        "campaign": {"name": spec.name, "description": spec.description, "runs": len(rows),
                     "grid_points": len(by_point), "scenarios": spec.scenarios,
                     "seeds": list(spec.seeds), "engine_time_s": round(engine_s, 3),
                     "engine_hours": round(engine_s / 3600.0, 6),
                     "wall_s_this_invocation": round(wall_s, 3),
                     "wall_s_total": round(sum(i["wall_s"] for i in invocations), 3),
                     "run_compute_s": round(float(sum(r.get("compute_s") or 0.0
                                                      for r in rows)), 3)},
        "false_alarms": {"all_runs": _rate(rows), "nominal_runs": _rate(nominal),
                         "by_grid_point": {k: _rate(v) for k, v in sorted(by_point.items())}},
        "detection": _detection(rows),
        "j_est": j_est,
        "table1": table1,
    }


def write_figures(summary: dict, out: Path) -> list[Path]:
    """detection.png (probability against size, per target, a line per method) and
    delays.png (the empirical CDF of the delays); nothing when the campaign had no fault onsets."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    det = summary["detection"]
    written = []
    targets = sorted({t for m in det["probability"].values() for t in m})
    if targets:
        ncol = min(3, len(targets))
        nrow = -(-len(targets) // ncol)
        fig, axes = plt.subplots(nrow, ncol, figsize=(3.6 * ncol, 2.8 * nrow), squeeze=False,
                                 sharey=True)
        for ax in axes.flat[len(targets):]:
            ax.set_visible(False)
        for ax, target in zip(axes.flat, targets):
            sizes = set()
            for method, by_t in sorted(det["probability"].items()):
                pts = by_t.get(target)
                if not pts:
                    continue
                size = [p["size"] * 100 for p in pts]
                sizes.update(size)
                p = [p["p"] for p in pts]
                err = [[p_ - q["ci95"][0] for p_, q in zip(p, pts)],
                       [q["ci95"][1] - p_ for p_, q in zip(p, pts)]]
                ax.errorbar(size, p, yerr=err, marker="o", capsize=3, label=method.upper())
            ax.axhline(P_DETECT, color="grey", lw=0.8, ls="--")
            ax.set_title(target)
            ax.set_xscale("log")
            ax.set_xticks(sorted(sizes), [f"{v:g}" for v in sorted(sizes)], fontsize=7)
            ax.minorticks_off()
            ax.set_xlabel("fault size, % of nominal" if target != "actuator"
                          else "loss, %", fontsize=8)
        for row in axes:
            row[0].set_ylabel("P(detected, isolated)")
        axes[0][0].legend(fontsize=8)
        fig.suptitle(f"{summary['campaign']['name']}: detection against fault size")
        fig.tight_layout()
        written.append(out / "detection.png")
        fig.savefig(written[-1], dpi=110)
        plt.close(fig)
    raw = det["delays_raw"]
    if raw:  # the delay distribution of each target: its empirical CDF, a panel per method
        methods = sorted({k.split("/")[0] for k in raw})
        fig, axes = plt.subplots(1, len(methods), figsize=(4.8 * len(methods), 3.4),
                                 squeeze=False, sharey=True)
        for ax, method in zip(axes[0], methods):
            for name, d in raw.items():
                if name.split("/")[0] != method:
                    continue
                x = np.sort(np.asarray(d)) * 1000.0
                ax.step(x, np.arange(1, x.size + 1) / x.size, where="post",
                        label=f"{name.split('/')[1]} (n={x.size})")
            ax.set_title(method.upper())
            ax.set_xlabel("detection delay, ms")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
        axes[0][0].set_ylabel("fraction detected within")
        fig.suptitle(f"{summary['campaign']['name']}: detection delays (fresh onsets)")
        fig.tight_layout()
        written.append(out / "delays.png")
        fig.savefig(written[-1], dpi=110)
        plt.close(fig)
    return written
