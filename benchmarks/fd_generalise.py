"""Fault diagnosis on generated scenarios ("a real engine"): both sensor-FD methods, one table each.

    .venv/bin/python benchmarks/fd_generalise.py --runs 6 --duration 30 --profile faults-only
    .venv/bin/python benchmarks/fd_generalise.py --runs 50 --profile mixed --out out/gen.json
    .venv/bin/python benchmarks/fd_generalise.py --runs 40 --ecu-config variant.json  # a variant

Seeds ``--first-seed`` ... ``--first-seed + runs - 1`` of :func:`turbojet.scengen.random_scenario`
(``--profile``: mixed, faults-only, wear-only, lags-only, nominal), each run on the CLM with the
envelope ECU (told the hardware lags, not the health), once with ``--sensor-fd glr`` and once
with ``pam``. It measures, it never judges: it prints and exits 0 whatever the results (a run
that raises is listed with its error).

Per fault entry (``evaluate_run``):

* a loss or bias that sets a new level is *above the floor* when its change |new - previous|
  is at least the method's floor (:data:`turbojet.scengen.DETECTION_FLOORS`: GLR 0.3 %, PAM
  1 % biases; 1.5 % loss); it is *in time* when :func:`turbojet.metrics.compute_metrics`
  has it detected, isolated as its target, within the stated delay (0.10 s actuator, 0.20 s
  sensors); *late* when detected after it, *missed* when not detected (then "named" lists
  what the supervisor named until the target's next entry, the target itself included when
  named without its estimate moving half-way). A drift (``ramp_s``): compute_metrics reads the
  level at the onset tick, which a ramp has not moved yet, so a drift is scored here -- detected
  at the first tick its target is named with the estimate half-way from the level before to
  the true level of that tick; its deadline is the time the ramp crosses the floor plus the
  stated delay. Rows: abrupt actuator and sensor onsets, pairs (actuator and sensor in one
  tick), drifts, level changes; and apart, the entries below the floor.
* other kinds (gain, stuck, noise, valve stuck and rate limit) have no estimate: "named" is the
  first tick the supervisor names the target after the onset (before the target's next entry);
* clears (magnitude 0, a release) are reported by the metrics' ``clears`` / ``stuck_alarms``.

False alarms are the metrics' rising edges of "named faulty" on a target whose true level is
zero, less those on a target truly faulty by a kind the level columns do not carry (gain,
stuck, noise, valve). ``wrongly named`` is the metrics' ``wrongly_named_s`` summed over targets.
Steady-state tracking: |true rpm - reference| over the holds of the reference (constant for >= 1
s), from 1 s after the hold starts and 1 s after any fault entry (after a drift's ramp), not
while the valve is stuck: median and max over those ticks of all runs.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

from ecu.config import EcuConfig
from plant_sim.build import PlantOptions
from turbojet.metrics import compute_metrics, flagged, truly_faulty
from turbojet.runs import offline_run
from turbojet.scengen import DETECTION_FLOORS, PROFILES, STATED_DELAY_S, random_scenario
from turbojet_shared.model import SENSORS, TS
from turbojet_shared.scenario import Fault, FaultSchedule, Scenario, onset_tick

TARGETS = ("actuator", *SENSORS)
METHODS = ("glr", "pam")
CATEGORIES = ("actuator step", "sensor step", "pair: actuator", "pair: sensor",
              "actuator drift", "sensor drift", "actuator level", "sensor level")
HOLD_MIN_S = 1.0
SETTLE_S = 1.0


def _group(target: str) -> str:
    return "actuator" if target == "actuator" else "sensor"


def _valve_stuck(faults: list[Fault], n: int) -> np.ndarray:
    """The valve-stuck mask per tick (no steady tracking is judged while it holds)."""
    fs = FaultSchedule(faults)
    stuck = np.zeros(n, dtype=bool)
    for k in range(n):
        fs.advance(k)
        stuck[k] = fs.valve_stuck
    return stuck


def _named(cols: dict, k0: int, k1: int) -> list[str]:
    """Targets named in [k0, k1), in order of first naming."""
    first = []
    for t in TARGETS:
        idx = np.flatnonzero(flagged(cols, t)[k0:k1])
        if idx.size:
            first.append((int(idx[0]), t))
    return [t for _, t in sorted(first)]


def _hold_errors(cols: dict, faults: list[Fault],
                 valve_stuck: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """|rpm_true - rpm_ref| over the settled hold ticks (module docstring), and their times."""
    ref, n = cols["rpm_ref"], len(cols["t"])
    settle, hold_min = round(SETTLE_S / TS), round(HOLD_MIN_S / TS)
    use = np.zeros(n, dtype=bool)
    edges = np.flatnonzero(np.diff(ref) != 0) + 1
    for a, b in zip([0, *edges], [*edges, n], strict=True):
        if b - a >= hold_min:
            use[a + settle:b] = True
    for f in faults:
        k = onset_tick(f.onset_s)
        use[k:k + round((f.ramp_s + SETTLE_S) / TS) + 1] = False
    use &= ~valve_stuck
    return np.abs(cols["rpm_true"] - ref)[use], cols["t"][use]


def _drift_delay(cols: dict, f: Fault, method: str, prev: float, k0: int,
                 k_end: int) -> float | None:
    """A drift is detected at the first tick its target is named with the estimate at least
    half-way from the level before the drift to the true level of that tick."""
    if f.target == "actuator":
        level, est = cols["beta_true"], cols["beta_hat"]
    else:
        level, est = cols[f"bias_true_{f.target}"], cols[f"bias_hat_{method}_{f.target}"]
    w = slice(k0, k_end)
    moved = np.abs(level[w] - prev)
    ok = flagged(cols, f.target)[w] & (moved > 0) & (np.abs(est[w] - prev) >= 0.5 * moved)
    idx = np.flatnonzero(ok)
    return round(float(idx[0]) * TS, 3) if idx.size else None


def _entries(sc: Scenario, cols: dict, m: dict, method: str, truth: dict) -> list[dict]:
    n = len(cols["t"])
    faults = list(sc.faults)
    out = []
    for j, f in enumerate(faults):
        k0 = min(onset_tick(f.onset_s), n - 1)
        later = [onset_tick(g.onset_s) for g in faults
                 if g.target == f.target and g.onset_s > f.onset_s]
        k_end = min([n, *later])
        g = _group(f.target)
        e = {"onset_s": f.onset_s, "target": f.target, "kind": f.kind,
             "magnitude": f.magnitude, "ramp_s": f.ramp_s}
        if f.magnitude == 0.0:
            e["category"] = "clear"
        elif f.kind in ("loss", "bias"):
            col = "beta_true" if f.target == "actuator" else f"bias_true_{f.target}"
            prev = float(cols[col][k0 - 1]) if k0 > 0 else 0.0
            change = abs(f.magnitude - prev)
            pair = any(h.onset_s == f.onset_s and _group(h.target) != g and h.magnitude != 0.0
                       for h in faults)
            cat = (f"{g} drift" if f.ramp_s > 0 else f"{g} level" if prev != 0.0
                   else f"pair: {g}" if pair else f"{g} step")
            floor = DETECTION_FLOORS[method][g]
            deadline = STATED_DELAY_S[g]
            mf = m["faults"][j]
            if f.ramp_s > 0:  # compute_metrics reads a drift's first tick as its level
                deadline += f.ramp_s * min(1.0, floor / max(change, 1e-12))
                delay = _drift_delay(cols, f, method, prev, k0, k_end)
                ok = delay is not None
            else:
                delay = mf.get("detection_delay_s")
                ok = bool(mf.get("detected")) and mf.get("isolated_as") == f.target
            named = None if ok else _named(cols, k0, k_end)
            e.update(category=cat, previous=round(prev, 6), above_floor=change >= floor - 1e-12,
                     deadline_s=round(deadline, 3), detected=ok, delay_s=delay,
                     in_time=ok and delay is not None and delay <= deadline + 1e-9,
                     named=named)
        else:
            idx = np.flatnonzero(flagged(cols, f.target)[k0:k_end])
            delay = round(float(idx[0]) * TS, 3) if idx.size else None
            e.update(category="other", detected=delay is not None, delay_s=delay,
                     deadline_s=STATED_DELAY_S[g],
                     in_time=delay is not None and delay <= STATED_DELAY_S[g] + 1e-9)
        if e["category"] != "clear" and not e.get("in_time"):
            e["named_within_1s"] = [t for t in _named(cols, k0, min(k_end, k0 + 100))
                                    if t != f.target]
        out.append(e)
    return out


def evaluate_run(seed: int, method: str = "glr", profile: str = "mixed",
                 duration_s: float = 60.0, ecu: dict | None = None,
                 plant_model: str = "clm") -> dict:
    """Generate seed's scenario, run it on the CLM with ``method``, and measure it (module
    docstring); ``ecu``: EcuConfig fields over the defaults (``--ecu-config``);
    ``plant_model``: "clm" or "clm-physical" (``--plant-model``). A run that
    raises returns its error instead of the measurements."""
    t0 = time.perf_counter()
    res: dict = {"seed": seed, "method": method, "profile": profile, "duration_s": duration_s}
    try:
        sc = random_scenario(seed, duration_s=duration_s, profile=profile)
        res["scenario"] = sc.name
        res["description"] = sc.description
        cfg = EcuConfig.model_validate({**(ecu or {}), "sensor_fd": method,
                                        "ecu_model": "envelope"})
        cols = offline_run(sc, cfg, seed=sc.seed, plant=PlantOptions(model=plant_model))
        m = compute_metrics(cols, scenario=sc.name, seed=sc.seed, faults=list(sc.faults),
                            method=method, controller=cfg.controller, ftc=cfg.ftc)
        n = len(cols["t"])
        valve_stuck = _valve_stuck(list(sc.faults), n)
        truth = truly_faulty(list(sc.faults), n)
        # the metrics judge healthiness by every fault kind (turbojet.metrics.truly_faulty)
        false = m.get("false_alarm_events", [])
        err, t_err = _hold_errors(cols, list(sc.faults), valve_stuck)
        wrongly = m.get("wrongly_named_s") or {}
        res.update(
            entries=_entries(sc, cols, m, method, truth),
            false_alarms=len(false), false_alarm_events=false,
            false_alarms_metrics=m.get("false_alarms"),
            stuck_alarms=m.get("stuck_alarms", []), clears=m.get("clears", []),
            wrongly_named_s=round(sum(v or 0.0 for v in wrongly.values()), 3),
            wrongly_named_by_target=wrongly, alarms_total=m.get("alarms_total"),
            hold_err_median=float(np.median(err)) if err.size else None,
            hold_err_max=float(np.max(err)) if err.size else None,
            hold_err_max_t=float(t_err[np.argmax(err)]) if err.size else None,
            hold_err_ticks=int(err.size),
            hold_err=[round(float(x), 1) for x in err[::10]],  # every 10th tick, for medians
            rpm_rmse=m["tracking"]["rpm_rmse"])
    except Exception as exc:  # noqa: BLE001 -- measured, never judged: the table lists it
        res["error"] = f"{type(exc).__name__}: {exc}"
        res["traceback"] = traceback.format_exc(limit=6)
    res["wall_s"] = round(time.perf_counter() - t0, 2)
    return res


def _fmt_delay(ds: list[float]) -> str:
    return f"{np.median(ds):.2f} / {max(ds):.2f}" if ds else "-"


def _pct(a: int, b: int) -> str:
    return f"{a}/{b}" + (f" ({100 * a / b:.0f} %)" if b else "")


def table(method: str, results: list[dict], profile: str, duration_s: float) -> str:
    ok = [r for r in results if "error" not in r]
    entries = [(r["seed"], e) for r in ok for e in r["entries"]]
    fl = DETECTION_FLOORS[method]
    lines = [(f"== {method.upper()}: {len(results)} runs x {duration_s:g} s, profile {profile}, "
              f"floors bias {100 * fl['sensor']:g} % / loss {100 * fl['actuator']:g} %; "
              f"{sum(r['wall_s'] for r in results):.0f} s wall, sum of runs =="),
             (f"{'faults':<26}{'n':>5}{'in time':>16}{'late':>6}{'missed':>8}"
              f"{'delay med/max s':>17}")]

    def row(label: str, es: list[dict]) -> None:
        it = sum(e["in_time"] for e in es)
        late = sum(e["detected"] and not e["in_time"] for e in es)
        ds = [e["delay_s"] for e in es if e["detected"] and e["delay_s"] is not None]
        lines.append(f"{label:<26}{len(es):>5}{_pct(it, len(es)):>16}{late:>6}"
                     f"{len(es) - it - late:>8}{_fmt_delay(ds):>17}")

    judged = [e for _, e in entries if "above_floor" in e]
    lines.append("loss / bias above the floor:")
    for cat in CATEGORIES:
        row(f"  {cat}", [e for e in judged if e["category"] == cat and e["above_floor"]])
    row("  ALL above floor", [e for e in judged if e["above_floor"]])
    row("below floor (info)", [e for e in judged if not e["above_floor"]])
    others = [e for _, e in entries if e["category"] == "other"]
    if others:
        lines.append("other kinds (no estimate; named):")
    for kind in sorted({f"{_group(e['target'])} {e['kind']}" for e in others}):
        row(f"  {kind}", [e for e in others if f"{_group(e['target'])} {e['kind']}" ==
                               kind])
    clears = [c for r in ok for c in r["clears"]]
    ca = [c["cleared_after_s"] for c in clears if c.get("cleared_after_s") is not None]
    lines.append(f"clears {len(clears)} (cleared after med/max {_fmt_delay(ca)} s, "
                 f"{len(clears) - len(ca)} never)")
    fa = sum(r["false_alarms"] for r in ok)
    lines.append(f"false alarms {fa} in {sum(r['false_alarms'] > 0 for r in ok)} runs | stuck "
                 f"alarms {sum(len(r['stuck_alarms']) for r in ok)} | wrongly named "
                 f"{sum(r['wrongly_named_s'] for r in ok):.2f} s | alarms total "
                 f"{sum(r['alarms_total'] or 0 for r in ok)}")
    err = [x for r in ok for x in r["hold_err"]]
    mx = [r for r in ok if r["hold_err_max"] is not None]
    if err and mx:
        w = max(mx, key=lambda r: r["hold_err_max"])
        lines.append(f"steady |rpm - ref| over holds: median {np.median(err):.1f} rpm, max "
                     f"{w['hold_err_max']:.1f} rpm (seed {w['seed']} t {w['hold_err_max_t']:g} s;"
                     f" {sum(r['hold_err_ticks'] for r in ok) * TS:.0f} s of holds)")
    else:
        lines.append("steady |rpm - ref| over holds: no hold of >= 2 s")
    bad = [(s, e) for s, e in entries if e["category"] != "clear" and not e["in_time"]
           and e.get("above_floor", True)]
    if bad:
        lines.append("not in time (above floor, other kinds):")
    for s, e in bad:
        what = (f"{e['kind']} {e['magnitude']:+g}" + (f" from {e['previous']:+g}"
                if e.get("previous") else "") + (f" ramp {e['ramp_s']:g}s" if e["ramp_s"] else ""))
        got = (f"late {e['delay_s']:.2f} s > {e['deadline_s']:.2f}" if e["detected"]
               else f"missed, named {e.get('named')}")
        lines.append(f"  seed {s:>4} t {e['onset_s']:>6.2f} {e['target']:<8} {what:<32} "
                     f"[{e['category']}] {got}; others named in 1 s {e['named_within_1s']}")
    fas = [(r["seed"], ev) for r in ok for ev in r["false_alarm_events"]]
    if fas:
        lines.append("false alarms: " + ", ".join(f"seed {s} {ev['target']}@{ev['t']:g}s"
                                                  for s, ev in fas[:30])
                     + (f" ... (+{len(fas) - 30})" if len(fas) > 30 else ""))
    for r in results:
        if "error" in r:
            lines.append(f"  seed {r['seed']}: ERROR {r['error']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=1)
    ap.add_argument("--profile", default="mixed", choices=sorted(PROFILES))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--duration", type=float, default=60.0, help="s per run")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--out", type=Path, default=None, help="write every result as JSON")
    ap.add_argument("--ecu-config", type=Path, default=None,
                    help="a JSON file of EcuConfig fields over the defaults (a variant to compare)")
    ap.add_argument("--plant-model", default="clm", choices=("clm", "clm-physical"),
                    help="the CLM's rotor: the light one or the physical one")
    a = ap.parse_args(argv)
    ecu = None
    if a.ecu_config is not None:
        try:
            ecu = json.loads(a.ecu_config.read_text("utf-8"))
            EcuConfig.model_validate({**ecu, "ecu_model": "envelope"})
        except (OSError, ValueError) as exc:  # pydantic's ValidationError is a ValueError
            ap.error(f"--ecu-config {a.ecu_config}: {exc}")
    methods = [x for x in a.methods.split(",") if x]
    jobs = [(s, fd) for s in range(a.first_seed, a.first_seed + a.runs) for fd in methods]
    t0 = time.perf_counter()
    results: list[dict] = []
    try:
        with ProcessPoolExecutor(max_workers=max(1, a.workers)) as pool:
            futs = {pool.submit(evaluate_run, s, fd, a.profile, a.duration, ecu,
                                a.plant_model): (s, fd)
                    for s, fd in jobs}
            for i, fut in enumerate(as_completed(futs), 1):
                s, fd = futs[fut]
                try:
                    r = fut.result()
                except Exception as exc:  # noqa: BLE001 -- a dead worker: listed like a failed run
                    r = {"seed": s, "method": fd, "error": f"{type(exc).__name__}: {exc}",
                         "wall_s": 0.0}
                results.append(r)
                print(f"[{i}/{len(jobs)}] seed {s} {fd} {r['wall_s']:.1f} s"
                      + (f" ERROR {r['error']}" if "error" in r else ""),
                      file=sys.stderr, flush=True)
    except Exception as exc:  # noqa: BLE001 -- print what ran, whatever broke
        print(f"pool failed: {type(exc).__name__}: {exc}", file=sys.stderr)
    wall = time.perf_counter() - t0
    results.sort(key=lambda r: (r["seed"], r["method"]))
    for fd in methods:
        print(table(fd, [r for r in results if r["method"] == fd], a.profile, a.duration))
        print()
    print(f"{len(results)} runs, {sum(r.get('duration_s', 0) for r in results):.0f} s of engine "
          f"time in {wall:.0f} s wall ({a.workers} workers)")
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps({"args": {k: str(v) for k, v in vars(a).items()},
                                     "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
