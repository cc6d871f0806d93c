"""metrics.json from a run's columns (offline trace or decoded bus log alike).

Only columns the wire carries are used (rpm_ref, rpm_true, fuel, true fault levels, ECU
estimates and flags), so ``turbojet simulate`` and ``turbojet run``/``report`` compute the same
numbers from the same (quantised) values. Definitions (docs/fd.md, docs/ftc.md):

- ``tracking.rpm_rmse`` / ``rpm_max_abs_error``: true RPM against the reference over the run.
- per actuator fault: ``peak_abs_error_rpm`` = max |true RPM - reference| within 3 s after onset;
  ``settling_time_s`` = time from onset until |error| enters and stays inside
  ``SETTLING_BAND_RPM`` up to the next change of reference or fault (null if never).
- per fault entry: ``detected``, ``detection_delay_s`` (onset until the supervisor names the
  target faulty and its estimate has moved at least half-way from the previous level to the new),
  ``isolated_as``, ``estimate_rmse`` (true minus estimate, detection to the next change).
- ``false_alarms``: detection events (rising edges of "target named faulty") on a target that
  is healthy at that tick (no fault of any kind active: the *truly faulty* mask below).

Faults that clear. The level columns only carry loss and bias, and a rising edge misses an alarm
that never clears, so these use the scenario's ``faults`` (:class:`FaultSchedule`, one tick per
row, n = len(t)) for a per-tick *truly faulty* mask per target: the actuator when loss > 0, the
valve is stuck or its rate is limited (finite); a sensor when its bias != 0, gain != 0, it is
stuck or it has extra noise > 0 (any kind active). A *clear* is a tick where a target goes from
truly faulty to healthy (whichever kind ended).

- ``GRACE_AFTER_CLEAR_S`` (1.0 s): after a clear the ECU may keep naming that target this long.
  The supervisor clears only after ``clear_ticks`` = 50 ticks (0.5 s) of its statistic below
  the clear level (``clear_ratio`` x threshold), and the windowed statistics must first refill
  with healthy samples before they drop there; 1 s covers both with margin, and anything
  longer is an alarm that failed to clear.
- ``wrongly_named_s``: {target: seconds} for all six targets, the time the target is named while
  truly healthy, except the ticks inside the grace window after a clear of that same target
  (up to its next onset). A sensor named while another sensor or the actuator is the faulty
  one counts: that is misisolation.
- ``stuck_alarms``: [{target, cleared_at_s, named_for_s}], one per clear whose target is named
  at the clear and still named, continuously, when the grace ends (the grace ending inside the
  run and before the next onset of that target). ``named_for_s``: how long it stayed named
  continuously from the clear, up to the next onset of that target or the end of the run.
- ``clears``: [{target, t_s, cleared_after_s}] for every clear: ``cleared_after_s`` = time from
  the clear until the target is no longer named (0.0 if not named at the clear; null if still
  named at the end of the run or at the next onset of that target).
- ``health`` (envelope ECU, offline): the estimated component health at the end and its
  largest magnitude per parameter, and ``degraded_s``.
- ``alarms_total`` = ``false_alarms`` + len(``stuck_alarms``). ``false_alarms`` judges
  healthiness by the same mask, so a detection of a gain, stuck, noise or valve fault is not a
  false alarm, and an alarm is counted once as false (it rose on a healthy target) or as stuck
  (it rose on a fault and outlived the clear's grace).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ecu.status import Isolated
from turbojet_shared.model import SENSORS, TS
from turbojet_shared.scenario import Fault, FaultSchedule, onset_tick

__all__ = [
    "GRACE_AFTER_CLEAR_S",
    "PEAK_WINDOW_S",
    "SETTLING_BAND_RPM",
    "clear_metrics",
    "compute_metrics",
    "flagged",
    "truly_faulty",
]

SETTLING_BAND_RPM = 100.0
PEAK_WINDOW_S = 3.0
GRACE_AFTER_CLEAR_S = 1.0
TARGETS = ("actuator", *SENSORS)

Columns = dict[str, np.ndarray]


def _level_col(target: str) -> str:
    return "beta_true" if target == "actuator" else f"bias_true_{target}"


def _estimate_col(target: str, method: str) -> str:
    return "beta_hat" if target == "actuator" else f"bias_hat_{method}_{target}"


def flagged(cols: Columns, target: str) -> np.ndarray:
    """Boolean per tick: the supervisor names ``target`` faulty."""
    if target == "actuator":
        return np.nan_to_num(cols["act_detected"]) > 0.5
    want = int(Isolated.of(target))
    return (np.nan_to_num(cols["sens_detected"]) > 0.5) & (cols["isolated"] == want)


def _round(x: float | None, nd: int = 6) -> float | None:
    if x is None or not math.isfinite(x):
        return None
    return round(float(x), nd)


def _change_ticks(cols: Columns, n: int) -> np.ndarray:
    """Ticks where the reference or any true fault level changes."""
    keys = ["rpm_ref", "beta_true", *(f"bias_true_{s}" for s in SENSORS)]
    ch = np.zeros(n, dtype=bool)
    for key in keys:
        v = cols[key]
        ch[1:] |= v[1:] != v[:-1]
    return np.flatnonzero(ch)


def _settling(err: np.ndarray, k0: int, k1: int) -> float | None:
    inside = np.abs(err[k0:k1]) <= SETTLING_BAND_RPM
    if not inside.any() or not inside[-1]:
        return None
    outside = np.flatnonzero(~inside)
    first_in = 0 if outside.size == 0 else outside[-1] + 1
    return first_in * TS


def _fault_entry(cols: Columns, faults: list[Fault], j: int, method: str, n: int) -> dict:
    f = faults[j]
    k0 = min(onset_tick(f.onset_s), n - 1)
    later = [onset_tick(g.onset_s) for g in faults if g.target == f.target and g.onset_s > f.onset_s]
    k_end = min([n, *later])
    flag = flagged(cols, f.target)
    entry: dict[str, Any] = {
        "target": f.target,
        "kind": f.kind,
        "onset_s": f.onset_s,
        "magnitude": f.magnitude,
        "detected": False,
        "detection_delay_s": None,
        "isolated_as": None,
        "estimate_rmse": None,
    }
    window = slice(k0, k_end)
    named = _named_targets(cols, window)
    if f.kind not in ("loss", "bias"):  # gain, stuck, noise, valve: no level column
        if f.magnitude == 0.0:
            still = flag[window]
            entry["detected"] = None
            entry["cleared_after_s"] = (
                _round(float(np.argmin(still)) * TS) if (~still).any() else None)
            return entry
        hits = np.flatnonzero(flag[window])
        if hits.size:
            entry.update(detected=True, detection_delay_s=_round(hits[0] * TS),
                         isolated_as=f.target)
        elif named:
            entry["isolated_as"] = named[0]
        return entry
    level = cols[_level_col(f.target)]
    prev = float(level[k0 - 1]) if k0 > 0 else 0.0
    new = float(f.magnitude) if f.ramp_s > 0.0 else float(level[k0])
    est = cols[_estimate_col(f.target, method)]
    if new == 0.0:
        # a clearing entry: report when the supervisor stopped naming the target
        still = flag[window]
        entry["detected"] = None
        entry["cleared_after_s"] = (
            _round(float(np.argmin(still)) * TS) if (~still).any() else None
        )
        return entry
    if f.ramp_s > 0.0:  # a drift: half-way to where the level is at that tick
        moved = np.abs(level[window] - prev)
        halfway = (moved > 0.0) & (np.abs(est[window] - prev) >= 0.5 * moved)
    else:
        halfway = np.abs(est[window] - prev) >= 0.5 * abs(new - prev)
    hits = np.flatnonzero(flag[window] & halfway)
    if hits.size:
        kd = k0 + int(hits[0])
        entry["detected"] = True
        entry["detection_delay_s"] = _round(hits[0] * TS)
        entry["isolated_as"] = f.target
        err = level[kd:k_end] - est[kd:k_end]
        entry["estimate_rmse"] = _round(float(np.sqrt(np.mean(err**2))), 8)
    elif named:
        entry["isolated_as"] = named[0]
    return entry


def _named_targets(cols: Columns, window: slice) -> list[str]:
    """Targets the supervisor named in ``window``, in order of first naming."""
    first: list[tuple[int, str]] = []
    for target in ("actuator", *SENSORS):
        idx = np.flatnonzero(flagged(cols, target)[window])
        if idx.size:
            first.append((int(idx[0]), target))
    return [t for _, t in sorted(first)]


def false_alarm_events(cols: Columns, faulty: dict[str, np.ndarray] | None = None
                       ) -> list[dict]:
    """Rising edges of 'named faulty' on targets that are healthy at that tick: by
    ``faulty`` (:func:`truly_faulty`, every fault kind) where given, else by the level
    columns (loss and bias)."""
    events = []
    for target in ("actuator", *SENSORS):
        fl = flagged(cols, target)
        rise = np.flatnonzero(fl[1:] & ~fl[:-1]) + 1
        if fl.size and fl[0]:
            rise = np.concatenate([[0], rise])
        healthy = (~faulty[target] if faulty is not None
                   else cols[_level_col(target)] == 0.0)
        for k in rise:
            if healthy[k]:
                events.append({"t": _round(float(cols["t"][k])), "target": target})
    return sorted(events, key=lambda e: e["t"])


def _fault_row(fs: FaultSchedule) -> np.ndarray:
    """Truly faulty per target (order TARGETS) at the schedule's current tick."""
    act = fs.beta > 0.0 or fs.valve_stuck or math.isfinite(fs.valve_rate)
    sens = (fs.bias != 0.0) | (fs.gain != 0.0) | fs.stuck | (fs.noise > 0.0)
    return np.concatenate([[act], sens])


def truly_faulty(faults: list[Fault], n: int) -> dict[str, np.ndarray]:
    """{target: boolean per tick k = 0..n-1}: any fault kind of the target is active."""
    fs = FaultSchedule(faults)
    onsets = sorted({onset_tick(f.onset_s) for f in faults})
    starts: list[int] = []
    rows: list[np.ndarray] = []
    k, j = 0, 0
    while k < n:
        fs.advance(k)
        starts.append(k)
        rows.append(_fault_row(fs))
        if fs.ramping:
            k += 1
            continue
        while j < len(onsets) and onsets[j] <= k:
            j += 1
        k = onsets[j] if j < len(onsets) else n  # nothing changes until the next onset
    if not starts:
        return {t: np.zeros(0, dtype=bool) for t in TARGETS}
    lengths = np.diff([*starts, n])
    mask = np.repeat(np.asarray(rows, dtype=bool), lengths, axis=0)
    return {t: mask[:, i] for i, t in enumerate(TARGETS)}


def _run_length(x: np.ndarray) -> int:
    """Number of leading True values of ``x``."""
    off = np.flatnonzero(~x)
    return int(off[0]) if off.size else int(x.size)


def clear_metrics(cols: Columns, faults: list[Fault]) -> dict[str, Any]:
    """``wrongly_named_s``, ``stuck_alarms`` and ``clears`` (see the module docstring)."""
    n = len(cols["t"])
    t = cols["t"]
    grace = round(GRACE_AFTER_CLEAR_S / TS)
    faulty = truly_faulty(faults, n)
    wrongly: dict[str, float | None] = {}
    stuck: list[dict[str, Any]] = []
    clears: list[dict[str, Any]] = []
    for target in TARGETS:
        bad, named = faulty[target], flagged(cols, target)
        cleared = np.flatnonzero(bad[:-1] & ~bad[1:]) + 1
        onsets = np.flatnonzero(~bad[:-1] & bad[1:]) + 1
        excused = np.zeros(n, dtype=bool)
        for k in cleared:
            later = onsets[onsets > k]
            k_end = int(later[0]) if later.size else n  # healthy span [k, k_end)
            excused[k:min(k + grace, k_end)] = True
            run = _run_length(named[k:k_end])
            t_k = _round(float(t[k]))
            clears.append({
                "target": target,
                "t_s": t_k,
                "cleared_after_s": None if run == k_end - k else _round(run * TS),
            })
            if k + grace < k_end and run > grace:
                stuck.append({"target": target, "cleared_at_s": t_k,
                              "named_for_s": _round(run * TS)})
        wrong = named & ~bad & ~excused
        wrongly[target] = _round(float(np.count_nonzero(wrong)) * TS)

    def key(e: dict[str, Any]) -> tuple[float, int]:
        return (e.get("t_s", e.get("cleared_at_s")) or 0.0, TARGETS.index(e["target"]))

    return {"wrongly_named_s": wrongly, "stuck_alarms": sorted(stuck, key=key),
            "clears": sorted(clears, key=key)}


def compute_metrics(
    cols: Columns,
    *,
    scenario: str,
    seed: int,
    faults: list[Fault],
    method: str = "glr",
    controller: str = "pi",
    ftc: bool = True,
    limits: dict[str, float] | None = None,
) -> dict[str, Any]:
    """Assemble metrics.json from run columns (see module docstring for every definition)."""
    n = len(cols["t"])
    err = cols["rpm_true"] - cols["rpm_ref"]
    changes = _change_ticks(cols, n)
    per_fault = []
    for f in faults:
        if f.target != "actuator":
            continue
        k0 = onset_tick(f.onset_s)
        if k0 >= n:
            continue
        k_peak = min(n, k0 + round(PEAK_WINDOW_S / TS))
        nxt = changes[changes > k0]
        k1 = int(nxt[0]) if nxt.size else n
        per_fault.append(
            {
                "onset_s": f.onset_s,
                "magnitude": f.magnitude,
                "peak_abs_error_rpm": _round(float(np.max(np.abs(err[k0:k_peak]))), 3),
                "settling_time_s": _round(_settling(err, k0, k1)),
            }
        )
    alarms = false_alarm_events(cols, truly_faulty(faults, n))
    out = {
        "scenario": scenario,
        "seed": seed,
        "ticks": n,
        "controller": controller,
        "ftc": ftc,
        "sensor_fd": method,
        "tracking": {
            "rpm_rmse": _round(float(np.sqrt(np.mean(err**2))), 4),
            "rpm_max_abs_error": _round(float(np.max(np.abs(err))), 4),
            "actuator_faults": per_fault,
        },
        "faults": [_fault_entry(cols, faults, j, method, n) for j in range(len(faults))],
        "false_alarms": len(alarms),
        "false_alarm_events": alarms,
    }
    out.update(clear_metrics(cols, faults))
    out["alarms_total"] = out["false_alarms"] + len(out["stuck_alarms"])
    health = health_metrics(cols)
    if health is not None:
        out["health"] = health
    fo = flameout_metrics(cols)
    if fo is not None:
        out["flameout"] = fo
    if limits is not None:
        out["protection"] = protection_metrics(cols, limits)
    return out


def flameout_metrics(cols: Columns) -> dict[str, Any] | None:
    """``flameout`` when the plant's combustor went out (engine_flags bit 2): when it did, when
    the ECU annunciated it (Mode FLAMEOUT) and the delay; None when it burned throughout."""
    from ecu.status import Mode
    from plant_sim.core import EngineFlags

    flags = cols.get("engine_flags")
    if flags is None:
        return None
    out_ = np.flatnonzero(np.nan_to_num(flags).astype(int) & int(EngineFlags.FLAMEOUT))
    if not out_.size:
        return None
    t = cols["t"]
    mode = cols.get("mode")
    ann = (np.flatnonzero(np.nan_to_num(mode, nan=-1) == Mode.FLAMEOUT)
           if mode is not None else np.zeros(0, dtype=int))
    at = float(t[out_[0]])
    seen = float(t[ann[0]]) if ann.size else None
    return {"plant_s": _round(at, 3), "annunciated_s": None if seen is None else _round(seen, 3),
            "delay_s": None if seen is None else _round(seen - at, 3)}


def health_metrics(cols: Columns) -> dict[str, Any] | None:
    """``health``: the ECU's estimated component health at the end of the run and its largest
    magnitude, and the time the engine was annunciated degraded (envelope ECU with component
    health; None where the columns are absent or empty: paper mode, whose ECU_HEALTH says
    HealthValid 0)."""
    names = ("etac", "flowc", "etat", "flowt")
    if any(f"health_{p}" not in cols for p in names):
        return None
    h = {p: np.asarray(cols[f"health_{p}"], dtype=float) for p in names}
    if not all(np.isfinite(v).any() for v in h.values()):
        return None
    if not any(np.count_nonzero(np.nan_to_num(v)) for v in h.values()):
        return None  # the paper's design estimates no health (its columns are zeros)
    deg = np.nan_to_num(np.asarray(cols.get("degraded", np.zeros(1)), dtype=float))
    return {
        "final": {p: _round(float(v[np.isfinite(v)][-1]), 6) for p, v in h.items()},
        "max_abs": {p: _round(float(np.nanmax(np.abs(v))), 6) for p, v in h.items()},
        "degraded_s": _round(float(np.count_nonzero(deg > 0.5)) * TS, 3),
    }


#: an excursion above a steady limit ends only after this long below it: a dip shorter than
#: that (a regulator chattering about the limit) is part of the excursion, not a new one
EXCURSION_DWELL_S = 1.0


def _excursions(v: np.ndarray, level: float) -> tuple[float, float, bool]:
    """(total, longest, open) for the samples of ``v`` above ``level``: the time in s above it,
    the longest excursion (dips below it shorter than :data:`EXCURSION_DWELL_S` do not end
    one) and whether the last one is still open at the end of the run. A missing sample
    continues the last finite one (the gap neither ends nor starts an excursion)."""
    x = np.asarray(v, dtype=float)
    fin = np.isfinite(x)
    if not fin.any():
        return 0.0, 0.0, False
    idx = np.maximum.accumulate(np.where(fin, np.arange(x.size), 0))
    above = (x[idx] > level) & (np.cumsum(fin) > 0)
    if not above.any():
        return 0.0, 0.0, False
    edges = np.diff(np.concatenate(([0], above.astype(np.int8), [0])))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    dwell = round(EXCURSION_DWELL_S / TS)
    keep = np.concatenate(([True], starts[1:] - ends[:-1] >= dwell))  # a run that starts anew
    m_starts = starts[keep]
    m_ends = np.concatenate((ends[:-1][keep[1:]], ends[-1:]))
    return (float(above.sum()) * TS, float((m_ends - m_starts).max()) * TS,
            bool(above[-1]))


def _limit_verdict(v: np.ndarray | None, steady: float, transient: float, allowed_s: float
                   ) -> dict[str, Any] | None:
    """One limit as engines state it: the peak, the time above the steady limit (total and the
    longest excursion), whether an excursion is still open when the run ends, and whether the
    transient allowance held -- never above the transient value, never above the steady limit
    for longer than the allowance (an open excursion counts as long as it has lasted)."""
    if v is None or not np.isfinite(v).any():
        return None
    peak = float(np.nanmax(v))
    total, longest, still = _excursions(v, steady)
    return {"steady": steady, "transient": transient, "allowance_s": allowed_s,
            "peak": _round(peak, 4), "time_above_steady_s": _round(total, 3),
            "longest_above_steady_s": _round(longest, 3), "open_at_end": still,
            "allowance_held": bool(peak <= transient and longest <= allowed_s + 1e-9)}


def protection_metrics(cols: Columns, limits: dict[str, float]) -> dict[str, Any]:
    """``protection``: the limits, what the run reached, and the ticks each loop had the fuel;
    ``per_limit``: each limit judged as engines state it (steady limit, transient allowance and
    its duration; the surge margin never at or below 1). ``exceeded``: above the steady limit
    at any sample (the allowance may still have held)."""
    from ecu.protection import Limiter

    def mx(c: str) -> float | None:
        v = cols.get(c)
        return None if v is None or not np.isfinite(v).any() else _round(float(np.nanmax(v)), 4)

    sm = cols.get("surge_margin")
    lim = cols.get("limiter")
    ticks = {}
    if lim is not None and np.isfinite(lim).any():
        ticks = {m.name.lower(): int(np.sum(lim == m.value)) for m in Limiter}
    observed = {
        "rpm_max": mx("rpm_true"),
        "t4_max_degC": mx("t4_true"),
        "surge_margin_min": (None if sm is None or not np.isfinite(sm).any()
                             else _round(float(np.nanmin(sm)), 4)),
    }
    exceeded = {
        "rpm": observed["rpm_max"] is not None and observed["rpm_max"] > limits["rpm_max"],
        "t4": observed["t4_max_degC"] is not None
        and observed["t4_max_degC"] > limits["t4_max_degC"],
        "surge": observed["surge_margin_min"] is not None
        and observed["surge_margin_min"] <= limits["surge_margin_min"],
    }
    per_limit = {
        "rpm": _limit_verdict(cols.get("rpm_true"), limits["rpm_max"],
                              limits["rpm_transient"], limits["rpm_transient_s"]),
        "t4": _limit_verdict(cols.get("t4_true"), limits["t4_max_degC"],
                             limits["t4_transient_degC"], limits["t4_transient_s"]),
        "surge": (None if observed["surge_margin_min"] is None else
                  {"min_allowed": limits["surge_margin_min"],
                   "min": observed["surge_margin_min"],
                   "held": not exceeded["surge"]}),
    }
    return {"limits": limits, "observed": observed, "exceeded": exceeded,
            "per_limit": per_limit, "limiter_ticks": ticks}
