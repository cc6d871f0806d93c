"""Figures of a run, in the spirit of the paper's Fig. 3-5 (one PNG per figure)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from turbojet_shared.model import SENSORS
from turbojet_shared.scenario import Fault

__all__ = ["bench_figures", "plot_compare", "plot_fd", "plot_response"]

Columns = dict[str, np.ndarray]


def _fault_label(f: Fault) -> str:
    if f.target == "actuator":
        return f"loss {f.magnitude:.0%}" if f.magnitude else "loss cleared"
    return f"{f.target} {f.magnitude:+.1%}" if f.magnitude else f"{f.target} cleared"


def _onsets(ax, faults: list[Fault], label: bool = False) -> None:
    """Fault onsets as dotted lines; ``label``: each named at the top of the panel."""
    for f in faults:
        ax.axvline(f.onset_s, color="0.4", ls=":", lw=0.9)
        if label:
            ax.annotate(f"{_fault_label(f)} @ {f.onset_s:g} s", (f.onset_s, 1.0),
                        xycoords=("data", "axes fraction"), xytext=(2, -2),
                        textcoords="offset points", fontsize=7, color="0.25", va="top")


def _detections(ax, metrics: dict | None, label: bool = False) -> None:
    """Each detection (onset + delay, metrics.json ``faults``) as a red triangle on the
    panel's top edge; ``label``: with its delay."""
    for f in (metrics or {}).get("faults", []):
        if f.get("detected") and f.get("detection_delay_s") is not None:
            t_det = f["onset_s"] + f["detection_delay_s"]
            ax.plot([t_det], [1.0], marker="v", color="C3", ms=6, clip_on=False,
                    transform=ax.get_xaxis_transform(),
                    label="detected" if label and not getattr(ax, "_det_labelled", False)
                    else None)
            ax._det_labelled = True
            if label:
                ax.annotate(f"detected +{f['detection_delay_s']:.2f} s", (t_det, 0.86),
                            xycoords=("data", "axes fraction"), xytext=(3, 0),
                            textcoords="offset points", fontsize=7, color="C3", va="top")


def _degraded(ax, cols: Columns, label: bool = False) -> None:
    """Shade the samples the ECU ran degraded (mode DEGRADED_STALE_INPUT: no fresh input)
    or the plant held its command (fuel_cmd_stale)."""
    t = cols["t"]
    bad = np.zeros(t.size, dtype=bool)
    if "mode" in cols:
        bad |= np.nan_to_num(cols["mode"], nan=-1) == 4
    if "fuel_cmd_stale" in cols:
        bad |= np.nan_to_num(cols["fuel_cmd_stale"]) > 0
    if not bad.any():
        return
    edges = np.flatnonzero(np.diff(np.r_[0, bad.astype(int), 0]))
    for i, (a, b) in enumerate(zip(edges[::2], edges[1::2])):
        ax.axvspan(t[a], t[min(b, t.size - 1)], color="C1", alpha=0.15, lw=0,
                   label="stale input / held command" if label and i == 0 else None)


def _legend(ax) -> None:
    if ax.get_legend_handles_labels()[1]:
        ax.legend(loc="best", fontsize=7)


def plot_response(cols: Columns, faults: list[Fault], path: Path, title: str,
                  metrics: dict | None = None) -> Path:
    """RPM against reference, fuel, P4 and T4 over time: fault onsets labelled, detections
    marked, degraded (stale-input) periods shaded, a legend in every panel."""
    t = cols["t"]
    fig, axes = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
    ax = axes[0]
    ax.plot(t, cols["rpm_meas"], color="C1", lw=0.7, alpha=0.85, label="measured RPM")
    ax.plot(t, cols["rpm_true"], color="C0", lw=1.2, label="true RPM")
    ax.plot(t, cols["rpm_ref"], "k--", lw=1, label="reference")
    ax.set_ylabel("RPM [rpm]")
    axes[1].plot(t, cols["fuel_cmd"], lw=1, label="fuel command")
    if "fuel_applied" in cols and np.isfinite(cols["fuel_applied"]).any():
        axes[1].plot(t, cols["fuel_applied"], lw=0.8, ls="--", label="fuel applied (valve)")
    axes[1].set_ylabel("fuel [g/s]")
    axes[2].plot(t, cols["p4_meas"], lw=0.8, label="measured P4")
    axes[2].set_ylabel("P4 [hPa]")
    axes[3].plot(t, cols["t4_meas"], lw=0.8, label="measured T4")
    if "t4_true" in cols and np.isfinite(cols["t4_true"]).any():
        axes[3].plot(t, cols["t4_true"], lw=0.8, alpha=0.8, label="true T4")
    axes[3].set_ylabel("T4 [degC]")
    axes[3].set_xlabel("time [s]")
    for i, a in enumerate(axes):
        _onsets(a, faults, label=i == 0)
        _detections(a, metrics, label=i == 0)
        _degraded(a, cols, label=i == 0)
        a.grid(alpha=0.3)
        _legend(a)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_fd(
    cols: Columns, faults: list[Fault], out: Path, title: str, thresholds: dict[str, float],
    metrics: dict | None = None,
) -> list[Path]:
    """Estimate against true level and statistic against threshold (log scale) per faulty
    target, like Fig. 3a-b, 4a-b and 5: ``fd_<target>.png``."""
    t = cols["t"]
    paths = []
    for target in sorted({f.target for f in faults}, key=lambda s: ("actuator", *SENSORS).index(s)):
        fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
        if target == "actuator":
            a1.plot(t, cols["beta_hat"], lw=1.2, label="estimated beta (modified KF)")
            a1.plot(t, cols["beta_true"], "k--", lw=1, label="true beta", zorder=5)
            a1.set_ylabel("loss of effectiveness")
            a2.semilogy(t, np.maximum(cols["d_beta"], 1e-3), lw=0.8, label="d_beta (Eq. 27)")
            a2.axhline(thresholds["actuator"], color="r", lw=1, label="threshold")
        else:
            # both estimates and the truth stay visible where they coincide: different
            # styles, the truth on top
            a1.plot(t, cols[f"bias_hat_pam_{target}"], color="C2", lw=2.2, alpha=0.5,
                    label="PAM estimate", zorder=2)
            a1.plot(t, cols[f"bias_hat_glr_{target}"], color="C0", lw=2.0, label="GLR estimate",
                    zorder=4)
            a1.plot(t, cols[f"bias_true_{target}"], "k--", lw=1, label="true bias", zorder=5)
            a1.set_ylabel(f"{target} bias [fraction of nominal]")
            a2.semilogy(t, np.maximum(cols[f"stat_glr_{target}"], 1e-3), lw=0.8, label="GLR l_i")
            a2.semilogy(t, np.maximum(cols[f"stat_pam_{target}"], 1e-3), lw=0.8, label="PAM d_tau")
            a2.axhline(thresholds["glr"], color="r", lw=1, label="GLR threshold")
            a2.axhline(thresholds["pam"], color="m", lw=1, ls="--", label="PAM threshold")
        a2.set_ylabel("test statistic")
        a2.set_xlabel("time [s]")
        mine = [f for f in faults if f.target == target]
        own = {"faults": [f for f in (metrics or {}).get("faults", [])
                          if f.get("target") == target]}
        for i, a in enumerate((a1, a2)):
            _onsets(a, mine, label=i == 0)
            _detections(a, own, label=i == 0)
            _degraded(a, cols)
            a.grid(alpha=0.3)
            a.legend(loc="best", fontsize=8)
        fig.suptitle(f"{title}: fault diagnosis of {target}")
        fig.tight_layout()
        p = out / f"fd_{target}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    return paths


def plot_compare(
    runs: dict[str, Columns], faults: list[Fault], path: Path, title: str
) -> Path:
    """Fuel, RPM, P4 and T4 of several runs of one scenario and seed overlaid, like the paper's
    Fig. 3c-f / 4c-f (SMC-FTC against PI, and FTC on against off); with engine protection on
    (envelope ECU) a fifth panel shows which loop had the fuel (``limiter``)."""
    from ecu.protection import Limiter

    limited = any("limiter" in c and np.isfinite(c["limiter"]).any() for c in runs.values())
    fig, axes = plt.subplots(5 if limited else 4, 1, figsize=(9, 12 if limited else 10),
                             sharex=True)
    if limited:
        for label, c in runs.items():
            axes[4].step(c["t"], c["limiter"], where="post", lw=0.9, label=label)
        axes[4].set_yticks([m.value for m in Limiter], [m.name.lower() for m in Limiter],
                           fontsize=7)
        axes[4].set_ylabel("limiter (has the fuel)")
        axes[4].grid(alpha=0.3)
        _onsets(axes[4], faults)
        axes[4].legend(loc="best", fontsize=8)
    first = next(iter(runs.values()))
    axes[1].plot(first["t"], first["rpm_ref"], "k--", lw=1, label="reference")
    # runs that coincide with one drawn before them are dashed over it (both stay visible)
    same: list[tuple[str, str]] = []
    drawn: list[tuple[str, np.ndarray]] = []
    for label, c in runs.items():
        twin = next((lb for lb, r in drawn if np.allclose(c["rpm_true"], r, rtol=0,
                                                             atol=1e-6)), None)
        if twin is not None:
            same.append((twin, label))
        style = {"ls": (0, (4, 3)), "lw": 1.3} if twin is not None else {"lw": 0.9}
        drawn.append((label, c["rpm_true"]))
        axes[0].plot(c["t"], c["fuel_cmd"], label=label, **style)
        axes[1].plot(c["t"], c["rpm_true"], label=label, **style)
        axes[2].plot(c["t"], c["p4_meas"], label=label, **style)
        axes[3].plot(c["t"], c["t4_meas"], label=label, **style)
    for i, (a, lab) in enumerate(zip(axes, ("fuel command [g/s]", "true RPM [rpm]", "P4 [hPa]",
                                            "T4 [degC]"))):
        a.set_ylabel(lab)
        _onsets(a, faults, label=i == 0)
        a.grid(alpha=0.3)
        _legend(a)
    axes[-1].set_xlabel("time [s]")
    if same:  # say why the curves lie on each other
        sensors = sorted({f.target for f in faults if f.target != "actuator"})
        why = (f": the {', '.join(sensors)} bias does not enter their speed loop" if sensors
               and all(f.target != "actuator" for f in faults) else "")
        title += "\n(" + "; ".join(f"{b} = {a}" for a, b in same) + why + ")"
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def bench_figures(out: Path, ecu_timing: dict, cyclictest_hist: dict[int, int],
                  trace_csv: Path, cyclictest: dict) -> list[Path]:
    """``turbojet bench``'s figures: ``lateness_hist.png`` (the ECU's watchdog wake-up
    lateness against cyclictest's at the same interval and priority) and ``per_tick.png``
    (sample -> command latency, core compute time and watchdog lateness per tick of the rig
    run)."""
    from hdrh.histogram import HdrHistogram

    paths = []
    fig, ax = plt.subplots(figsize=(9, 4.5))
    enc = (ecu_timing.get("histograms") or {}).get("lateness_us")
    ecu_v = ecu_c = np.zeros(0)
    if enc:
        h = HdrHistogram.decode(enc)
        pairs = [(i.value_iterated_to, i.count_at_value_iterated_to)
                 for i in h.get_recorded_iterator()]
        ecu_v, ecu_c = (np.array(x, dtype=float) for x in zip(*pairs)) if pairs else (ecu_v,
                                                                                     ecu_c)
    ct_v = np.array(sorted(cyclictest_hist), dtype=float)
    ct_c = np.array([cyclictest_hist[int(u)] for u in ct_v], dtype=float)
    both = np.concatenate([ecu_v, ct_v])
    bins = None
    if both.size:  # the same log-spaced bins for both: heights comparable
        lo = max(1.0, float(both.min()))
        bins = np.geomspace(lo, max(lo * 1.01, float(both.max()) * 1.01), 60)
    if ecu_v.size:
        ax.hist(np.clip(ecu_v, 1.0, None), bins=bins, weights=ecu_c, histtype="step", lw=1.2,
                label="ECU watchdog (rig run)")
        ax.axvline(ecu_timing["lateness_us"]["p99"], color="C0", ls="--", lw=0.8,
                   label=f"ECU p99 {ecu_timing['lateness_us']['p99']} us")
    if ct_v.size:
        ax.hist(np.clip(ct_v, 1.0, None), bins=bins, weights=ct_c, histtype="step", lw=1.2,
                label="cyclictest")
        if cyclictest.get("p99") is not None:
            ax.axvline(cyclictest["p99"], color="C1", ls="--", lw=0.8,
                       label=f"cyclictest p99 {cyclictest['p99']} us")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("wake-up lateness against the absolute 10 ms deadline [us]")
    ax.set_ylabel("periods")
    ax.set_title("Wake-up lateness: ECU loop against the OS floor (cyclictest)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(out / "lateness_hist.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    if trace_csv.is_file():
        import csv

        with trace_csv.open() as fh:
            rows = list(csv.DictReader(fh))

        def col(name: str) -> np.ndarray:
            return np.array([float(r.get(name) or "nan") for r in rows])

        t = col("t")
        fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
        for ax, name, label in ((axes[0], "latency_us", "sample -> command [us]"),
                                (axes[1], "compute_us", "EcuCore.step [us]"),
                                (axes[2], "lateness_us", "watchdog lateness [us]")):
            v = col(name)
            ax.plot(t, v, ".", ms=1.5, label=name)
            ok = np.isfinite(v)
            if ok.any():
                ax.axhline(np.percentile(v[ok], 99), color="C3", ls="--", lw=0.8,
                           label=f"p99 {np.percentile(v[ok], 99):.0f} us")
            ax.set_ylabel(label)
            ax.legend(loc="upper right", fontsize=8)
        axes[2].set_yscale("log")  # the floor and the rare spike both readable
        axes[-1].set_xlabel("t [s]")
        axes[0].set_title("Per tick over the rig run")
        fig.tight_layout()
        paths.append(out / "per_tick.png")
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    return paths
