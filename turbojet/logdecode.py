"""A recorded bus log (candump ``-l`` format, ``can.LogReader``) -> per-tick run columns.

Frames are checked and decoded with :func:`turbojet_shared.wire.codec.decode_log` (length, CRC,
SecOC MAC and freshness with the run's keys, counter, DBC ranges: rejected frames are counted,
never used) and assembled into rows keyed by the unwrapped ``Tick`` k, at t = k * 0.01 s. A
Tick further ahead than the time since the newest row allows (10 + 2 x elapsed / 10 ms), or
beyond ``max_ticks`` rows, is refused (``stale``): the rows are bounded by the scenario and by
the log's time span, whatever a sender puts in its Tick.

* ``PLANT_SENS_<S>`` (Tick): ``<s>_meas``, flags ``fuel_cmd_stale``, ``drill_active``;
* ``PLANT_APPLIED`` (Tick k, the interval [k-1, k)): ``fuel_applied`` and ``applied_source`` of
  row k-1 (the offline trace's ``fuel_applied[k]`` is the fuel over [k, k+1));
  ``PLANT_TIMING`` (realtime; no Tick, belongs to the ``PLANT_APPLIED`` before it): ``apply_us``
  of the same interval's row;
* ``PLANT_TRUTH_ENGINE`` (Tick): ``surge_margin`` (NaN when ComponentModel = 0), ``t4_true``,
  ``engine_flags`` (thrust is offline only);
* ``PLANT_TRUTH_RPM`` (Tick): ``rpm_true``; ``PLANT_TRUTH_FAULT_A``/``_B`` carry no Tick and
  belong to the ``PLANT_TRUTH_RPM`` sent before them: ``beta_true``, ``bias_true_<S>``;
* ``ECU_STATUS`` (Tick): ``rpm_ref``, ``mode``, ``act_detected``, ``sens_detected``,
  ``isolated``; ``ECU_FUEL_CMD`` (Tick; sent first of each step, before its ECU_STATUS):
  ``fuel_cmd``, ``cmd_valid``;
* ``ECU_ACT_FD``, ``ECU_PROTECT``, ``ECU_HEALTH`` (``health_etac .. health_flowt``,
  ``degraded``; empty when HealthValid is 0), ``ECU_GLR_<S>``, ``ECU_PAM_<S>``, ``ECU_TIMING``
  carry no Tick and belong to
  the ``ECU_STATUS`` the ECU sent before them (the ECU sends ECU_STATUS first in each batch):
  ``beta_hat``, ``d_beta``, ``bias_hat_glr_<S>``, ``stat_glr_<S>``, ``bias_hat_pam_<S>``,
  ``stat_pam_<S>``, ``lateness_us``, ``latency_us``, ``compute_us``.

``timing`` (metrics.json): HdrHistogram percentiles ``{n, p50, p99, p999, max}`` in us of the
ECU's ``lateness_us`` (watchdog wake-up; 0 in lockstep), ``latency_us`` (sample -> command),
``compute_us`` (``EcuCore.step``) and the plant's ``apply_us`` (command -> apply; values that
saturated the frame field count as 65535), ``overruns`` (ECU_TIMING frames flagged),
``applied_late_fraction`` (intervals after the first whose ``PLANT_APPLIED.Source`` is not
COMMAND), ``ticks_per_s`` over the running span (first to last ECU step, start-up excluded).

Only the first ECU batch of a Tick fills its row (a realtime hold batch repeats the last Tick:
counted as ``ecu_hold_batches``). The rows run from the first Tick to the last one that has
both the plant's truth and the ECU's status (a run cut short ends with a sample the ECU never
answered); gaps inside are forward-filled and counted (``frames.ticks_filled``).

The result has every trace column the wire carries (``turbojet_shared.wire.view.COLUMN_SIGNALS``),
so :func:`turbojet.report.write_outputs` computes the same metrics as the offline simulator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from plant_sim.control import HANDOVER_S
from turbojet_shared.model import SENSORS, TS
from turbojet_shared.realtime import TICK_MODULUS, TickUnwrapper
from turbojet_shared.scenario import MAX_BIAS, Fault, Reference, Scenario
from turbojet_shared.timing import summarize_us
from turbojet_shared.wire.codec import (
    ECU_STREAMS,
    Parser,
    decode_log,
    frame_counts,
)
from turbojet_shared.wire.ids import EVENT_MESSAGES, SecurityMonitor, decode_event
from turbojet_shared.wire.secoc import KeyRing
from turbojet_shared.wire.view import COLUMN_SIGNALS, CONTROLLERS, HEALTH_COLUMNS, HEALTH_SIGNALS

__all__ = ["DecodedLog", "decode_bus_log", "log_to_columns", "scenario_from_columns"]

_SENS = {f"PLANT_SENS_{s}": (f"{s.lower()}_meas", sig)
         for s, (_, sig) in zip(SENSORS, [COLUMN_SIGNALS[f"{s.lower()}_meas"] for s in SENSORS])}
_FD = {}
for _s in SENSORS:
    _FD[f"ECU_GLR_{_s}"] = (f"bias_hat_glr_{_s}", f"stat_glr_{_s}")
    _FD[f"ECU_PAM_{_s}"] = (f"bias_hat_pam_{_s}", f"stat_pam_{_s}")

#: columns the ECU's batch fills (forward-filled as a group)
ECU_COLS = ("rpm_ref", "mode", "act_detected", "sens_detected", "isolated", "fuel_cmd",
            "cmd_valid", "beta_hat", "d_beta", *(c for pair in _FD.values() for c in pair),
            "lateness_us", "latency_us", "compute_us", "limiter", "learning", "health_beta", "achievable_rpm",
            "sensor_hold", "sensors_failed", *HEALTH_COLUMNS, "degraded")
PLANT_COLS = ("rpm_true", "beta_true", *(f"bias_true_{s}" for s in SENSORS),
              "surge_margin", "t4_true", "engine_flags",
              *(f"{s.lower()}_meas" for s in SENSORS), "fuel_cmd_stale", "drill_active",
              "fuel_applied", "applied_source", "apply_us")
#: per-tick measurements: never forward-filled
_NO_FILL = ("lateness_us", "latency_us", "compute_us", "apply_us")
SENSOR_FD = ("glr", "pam")


class _TickGate:
    """Unwraps Ticks like :class:`TickUnwrapper`, refusing implausible ones (spoofed or a
    wild sender): more than ``10 + 2 * elapsed / TS`` ahead of the newest accepted Tick, or a
    row index at or beyond ``max_ticks``."""

    def __init__(self, max_ticks: int | None) -> None:
        self.unwrap = TickUnwrapper()
        self.max_ticks = max_ticks
        self.k0: int | None = None
        self.newest: int | None = None
        self.t_newest = 0.0
        self.refused = 0

    def __call__(self, tick: int, t: float) -> int | None:
        u = self.unwrap
        if u.last is not None:
            d = (int(tick) - u.last) % TICK_MODULUS
            if d >= TICK_MODULUS // 2:
                d -= TICK_MODULUS
            allowed = 10 + 2 * max(0.0, t - self.t_newest) / TS
            if d > allowed:
                self.refused += 1
                return None
        k = u(tick)
        if self.k0 is None:
            self.k0 = k
        if self.max_ticks is not None and not 0 <= k - self.k0 < self.max_ticks:
            self.refused += 1
            return None
        if self.newest is None or k > self.newest:
            self.newest, self.t_newest = k, t
        return k


@dataclass
class DecodedLog:
    """Columns of a bus log and what was learnt on the way."""

    cols: dict[str, np.ndarray]
    timing: dict[str, Any]
    frames: dict[str, Any]
    ecu: dict[str, Any] = field(default_factory=dict)  # controller/ftc/sensor_fd from ECU_STATUS
    drills: list[dict[str, Any]] = field(default_factory=list)
    #: which ECU sessions commanded, which one the plant obeyed (PLANT_CONTROL), alarms
    control: dict[str, Any] = field(default_factory=dict)
    #: the security events the processes reported (``*_SECURITY_EVENT``) and the ones this
    #: log's own rejections qualify (the recorder's view, the same rule)
    security: dict[str, Any] = field(default_factory=dict)


def _fill_cmd(rows: dict, k: int | None, fuel: float, valid: int) -> None:
    """The first valid command of a Tick fills its row; a hold's (CmdValid 0, the last Tick
    again) only where no valid one came."""
    if k is not None and (k not in rows["fuel_cmd"] or (valid and not rows["cmd_valid"][k])):
        rows["fuel_cmd"][k] = fuel
        rows["cmd_valid"][k] = valid


def decode_bus_log(path: str | Path, keys: KeyRing | None = None,
                   max_ticks: int | None = None) -> DecodedLog:
    """Decode a bus log into run columns, timing statistics and frame counts.

    ``keys``: authenticate every frame (None: payload checks only -- not for a run's
    metrics). ``max_ticks``: at most this many rows (the scenario's ticks)."""
    # two ECUs on one bus are two streams of commands and heartbeats, as the plant sees them
    ids = SecurityMonitor()
    seen_events: list[dict[str, Any]] = []

    def qualify(rej) -> None:
        if (ev := ids.record(rej.name, rej.reason, rej.t)) is not None and len(seen_events) < 100:
            seen_events.append({"t": round(ev.t, 6), "message": ev.message,
                                "reason": ev.reason, "failures": ev.failures})

    # a log's times are the recorder's (simulation time in lockstep), not the senders'
    # clocks: each frame's freshness is judged by its sender's chain (Parser window_us=None)
    parser = Parser(max_rejections=100_000, keys=keys, on_reject=qualify,
                    streams=ECU_STREAMS, window_us=None)
    reported: list[dict[str, Any]] = []
    reported_total = 0
    gate = _TickGate(max_ticks)
    rows: dict[str, dict[int, float]] = {c: {} for c in (*ECU_COLS, *PLANT_COLS)}
    status_ticks: set[int] = set()
    truth_ticks: set[int] = set()
    sensor_ticks: dict[int, int] = {}
    plant_k: int | None = None
    ecu_k: int | None = None
    hold_batches = 0
    lateness: list[float] = []
    latency: list[float] = []
    compute: list[float] = []
    apply: list[float] = []
    applied_k: int | None = None
    applied_first: int | None = None
    applied_late = applied_n = 0
    step_t: dict[int, float] = {}
    overruns = 0
    ecu: dict[str, Any] = {}
    drills: list[dict[str, Any]] = []
    commands_by_tag: dict[int, int] = {}
    in_charge: int | None = None  # the tag PLANT_CONTROL names
    control_frames = alarms = collisions = ignored_commands = 0
    alarm_t: list[float] = []
    handovers: list[dict[str, Any]] = []
    alarm = collision = False
    pending_cmd: dict[int, tuple] = {}  # each refused tag's latest command since PLANT_CONTROL
    #: a session not in charge starting to command (its first command after 0.5 s without
    #: any): when, and how long until the plant's alarm
    second: list[dict[str, Any]] = []
    last_ignored_t: dict[int, float] = {}
    last_control_t = -math.inf
    #: valid commands of the last Ticks: {Tick: [(tag, fuel)]}, to name who drove each interval
    recent_cmds: dict[int, list[tuple[int, float]]] = {}
    applied_by: dict[int, int] = {}
    applied_unknown = applied_switches = 0
    last_applied_tag: int | None = None
    t_first = t_last = None
    frames_total = 0

    with can.LogReader(str(path)) as reader:
        for f in decode_log(reader, parser=parser):
            frames_total += 1
            t_first = f.t if t_first is None else t_first
            t_last = f.t
            name, sg = f.name, f.signals
            if name in _SENS:
                k = gate(sg["Tick"], f.t)
                if k is None:
                    continue
                col, sig = _SENS[name]
                rows[col][k] = sg[sig]
                rows["fuel_cmd_stale"][k] = max(rows["fuel_cmd_stale"].get(k, 0), sg["FuelCmdStale"])
                rows["drill_active"][k] = max(rows["drill_active"].get(k, 0), sg["DrillActive"])
                sensor_ticks[k] = sensor_ticks.get(k, 0) + 1
            elif name == "PLANT_APPLIED":
                k = gate(sg["Tick"], f.t)
                applied_k = None if k is None else k - 1  # the row of [k-1, k)
                if k is None:
                    continue
                if applied_first is None:
                    applied_first = k
                elif k > applied_first:
                    applied_n += 1
                    applied_late += int(sg["Source"]) != 0
                rows["fuel_applied"][k - 1] = sg["FuelApplied"]
                rows["applied_source"][k - 1] = sg["Source"]
                if int(sg["Source"]) <= 1:  # an ECU's command drove [k-1, k): whose?
                    answered = (int(sg["Tick"]) - 1 - int(sg["CmdAge"])) % TICK_MODULUS
                    cands = recent_cmds.get(answered, [])
                    tags = {tg for tg, _ in cands}
                    if len(tags) > 1:
                        tags = {tg for tg, u in cands if abs(u - sg["FuelApplied"]) < 5e-5}
                    if len(tags) == 1:
                        (tag,) = tags
                        applied_by[tag] = applied_by.get(tag, 0) + 1
                        applied_switches += last_applied_tag is not None and tag != last_applied_tag
                        last_applied_tag = tag
                    else:
                        applied_unknown += 1
            elif name == "PLANT_TIMING":
                apply.append(sg["ApplyUs"])
                if applied_k is not None:
                    rows["apply_us"][applied_k] = sg["ApplyUs"]
            elif name == "PLANT_TRUTH_RPM":
                plant_k = gate(sg["Tick"], f.t)
                if plant_k is None:
                    continue
                rows["rpm_true"][plant_k] = sg["RpmTrue"]
                truth_ticks.add(plant_k)
            elif name == "PLANT_TRUTH_FAULT_A" and plant_k is not None:
                rows["beta_true"][plant_k] = sg["BetaTrue"]
                rows["bias_true_RPM"][plant_k] = sg["BiasRPM"]
                rows["bias_true_P2"][plant_k] = sg["BiasP2"]
            elif name == "PLANT_TRUTH_FAULT_B" and plant_k is not None:
                rows["bias_true_T2"][plant_k] = sg["BiasT2"]
                rows["bias_true_P4"][plant_k] = sg["BiasP4"]
                rows["bias_true_T4"][plant_k] = sg["BiasT4"]
            elif name == "PLANT_TRUTH_ENGINE":
                k = gate(sg["Tick"], f.t)
                if k is None:
                    continue
                modelled = bool(sg["ComponentModel"])
                rows["surge_margin"][k] = sg["SurgeMargin"] if modelled else np.nan
                rows["t4_true"][k] = sg["T4True"]
                rows["engine_flags"][k] = (sg["Surge"] | sg["Flameout"] << 1
                                           | sg["Overspeed"] << 2 | sg["SolverFail"] << 3)
            elif name == "ECU_STATUS":
                k = gate(sg["Tick"], f.t)
                if k is None:
                    ecu_k = None
                    continue
                if k in status_ticks:
                    ecu_k = None
                    hold_batches += 1
                    continue
                status_ticks.add(k)
                step_t[k] = f.t
                ecu_k = k
                rows["rpm_ref"][k] = sg["RpmRef"]
                rows["mode"][k] = sg["Mode"]
                rows["act_detected"][k] = sg["ActFaultDetected"]
                rows["sens_detected"][k] = sg["SensFaultDetected"]
                rows["isolated"][k] = sg["Isolated"]
                ecu = {"controller": CONTROLLERS[int(sg["Controller"])],
                       "ftc": bool(sg["FtcEnabled"]),
                       "sensor_fd": SENSOR_FD[int(sg["SensorFdMethod"])]}
            elif name == "ECU_FUEL_CMD":
                # sent first of its step (before the ECU_STATUS of its Tick); rows: _fill_cmd
                tag = int(sg["SessionTag"])
                commands_by_tag[tag] = commands_by_tag.get(tag, 0) + 1
                if sg["CmdValid"]:
                    tick16 = int(sg["Tick"])
                    recent_cmds.setdefault(tick16, []).append((tag, float(sg["FuelCmd"])))
                    if len(recent_cmds) > 256:
                        del recent_cmds[next(iter(recent_cmds))]
                k = gate(sg["Tick"], f.t)
                if in_charge is not None and tag != in_charge:
                    # a session the valve does not obey: not the row's -- unless the plant
                    # hands over to it on this very command (its PLANT_CONTROL comes after)
                    ignored_commands += 1
                    pending_cmd[tag] = (k, sg["FuelCmd"], sg["CmdValid"])
                    if f.t - last_ignored_t.get(tag, -math.inf) > HANDOVER_S:
                        second.append({"tag": tag, "t": round(f.t, 6),
                                       "alarm_after_s": 0.0 if alarm else None})
                    last_ignored_t[tag] = f.t
                    continue
                _fill_cmd(rows, k, sg["FuelCmd"], sg["CmdValid"])
            elif name == "ECU_TIMING":
                lateness.append(sg["LatenessUs"])
                overruns += int(sg["Overrun"])
                if ecu_k is not None:  # a step's (a hold batch has no latency or compute)
                    latency.append(sg["LatencyUs"])
                    compute.append(sg["ComputeUs"])
                    rows["lateness_us"][ecu_k] = sg["LatenessUs"]
                    rows["latency_us"][ecu_k] = sg["LatencyUs"]
                    rows["compute_us"][ecu_k] = sg["ComputeUs"]
            elif name == "ECU_ACT_FD":
                if ecu_k is not None:
                    rows["beta_hat"][ecu_k] = sg["BetaHat"]
                    rows["d_beta"][ecu_k] = sg["DBeta"]
            elif name == "ECU_PROTECT":
                if ecu_k is not None:
                    rows["limiter"][ecu_k] = sg["Limiter"]
                    rows["learning"][ecu_k] = sg["Learning"]
                    rows["health_beta"][ecu_k] = sg["HealthBeta"]
                    rows["achievable_rpm"][ecu_k] = sg["AchievableRpm"] or np.nan
                    rows["sensor_hold"][ecu_k] = sg["SensorHold"]
                    rows["sensors_failed"][ecu_k] = sg["SensorsFailed"]
            elif name == "ECU_HEALTH":
                if ecu_k is not None and sg["HealthValid"]:
                    for col, sig in zip(HEALTH_COLUMNS, HEALTH_SIGNALS, strict=True):
                        rows[col][ecu_k] = sg[sig]
                    rows["degraded"][ecu_k] = sg["Degraded"]
            elif name in _FD:
                if ecu_k is not None:
                    bias_col, stat_col = _FD[name]
                    rows[bias_col][ecu_k] = sg["BiasHat"]
                    rows[stat_col][ecu_k] = sg["Stat"]
            elif name == "PLANT_CONTROL":
                control_frames += 1
                since, last_control_t = last_control_t, f.t  # the previous frame's time
                tag = int(sg["InCharge"]) or None
                if tag != in_charge and in_charge is not None:
                    handovers.append({"t": round(f.t, 6), "tag": tag, "previous": in_charge})
                    if tag in pending_cmd:  # the command the plant handed over on
                        _fill_cmd(rows, *pending_cmd[tag])
                        ignored_commands -= 1
                    # the one that took over: the commands it sent before this frame said so
                    # were its start, not a second session
                    second[:] = [ep for ep in second
                                 if not (ep["tag"] == tag and ep["t"] >= since)]
                    last_ignored_t.pop(tag, None)
                pending_cmd.clear()
                in_charge = tag
                if sg["Alarm"] and not alarm:
                    alarms += 1
                    alarm_t.append(round(f.t, 6))
                    for ep in second:
                        if ep["alarm_after_s"] is None:
                            ep["alarm_after_s"] = round(f.t - ep["t"], 6)
                collisions += bool(sg["Collision"] and not collision)
                alarm, collision = bool(sg["Alarm"]), bool(sg["Collision"])
            elif name in ("TESTER_DRILL", "PLANT_DRILL_ACK"):
                drills.append({"t": f.t, "message": name,
                               **{k: v for k, v in sg.items() if k not in ("Crc", "Counter")}})
            elif name in EVENT_MESSAGES:
                reported_total += 1
                if len(reported) < 100:
                    reason, message = decode_event(sg)
                    reported.append({"t": round(f.t, 6), "sender": EVENT_MESSAGES[name],
                                     "reason": reason or "unknown", "message": message,
                                     "failures": int(sg["Failures"]),
                                     "events": int(sg["Events"])})

    both = status_ticks & truth_ticks
    if both:
        k0 = min(min(status_ticks), min(truth_ticks))
        k1 = max(both)
    else:
        k0, k1 = 0, -1
    n = k1 - k0 + 1
    cols: dict[str, np.ndarray] = {}
    ks = np.arange(k0, k0 + n)
    cols["t"] = ks * TS
    cols["k"] = ks.astype(float)
    filled: dict[str, int] = {}
    for c, data in rows.items():
        a = np.full(n, np.nan)
        for k, v in data.items():
            if k0 <= k <= k1:
                a[k - k0] = v
        miss = np.isnan(a)
        if miss.any() and (~miss).any() and c not in _NO_FILL:
            filled[c] = int(miss.sum())
            idx = np.where(~miss, np.arange(n), 0)
            np.maximum.accumulate(idx, out=idx)
            a = a[idx]
            first = int(np.flatnonzero(~np.isnan(a))[0])
            a[:first] = a[first]
        cols[c] = a
    stats = parser.stats()
    span = None if t_first is None else round(float(t_last - t_first), 3)
    counts = frame_counts(stats, stale=gate.refused)
    frames = {
        **counts,
        "total": stats["received"],
        "crc_errors": stats["crc_errors"],
        "mac_errors": stats["mac_errors"],
        "freshness_errors": stats["freshness_errors"],
        "late_errors": stats["late_errors"],
        "counter_errors": stats["counter_errors"],
        "range_errors": stats["range_errors"],
        "dlc_errors": stats["dlc_errors"],
        "authenticated": keys is not None,
        "lost": stats["lost"],
        "counter_restarts": stats["restarts"],  # a sender restarted (its counter from 0)
        "unknown": stats["unknown"],
        "ticks": n,
        "ticks_missing_sensors": int(sum(1 for k in range(k0, k1 + 1)
                                         if sensor_ticks.get(k, 0) < len(SENSORS))),
        "ticks_missing_ecu": int(sum(1 for k in range(k0, k1 + 1) if k not in status_ticks)),
        "ticks_missing_truth": int(sum(1 for k in range(k0, k1 + 1) if k not in truth_ticks)),
        "ticks_filled": filled,
        "ecu_hold_batches": hold_batches,
        "per_message": {m: c["received"] for m, c in stats["messages"].items() if c["received"]},
        "rejected_per_message": {
            m: r for m, c in stats["messages"].items()
            if (r := c["received"] - c["accepted"])
        },
    }
    run_span = None
    if len(step_t) > 1:
        ka, kb = min(step_t), max(step_t)
        run_span = (kb - ka, step_t[kb] - step_t[ka])
    timing = {
        "lateness_us": summarize_us(lateness),
        "latency_us": summarize_us(latency),
        "compute_us": summarize_us(compute),
        "apply_us": summarize_us(apply),
        "overruns": overruns,
        "applied_late_fraction": round(applied_late / applied_n, 6) if applied_n else None,
        "applied_intervals": applied_n,
        "timing_frames": len(lateness),
        "log_span_s": span,
        "ticks_per_s": (round(run_span[0] / run_span[1], 2)
                        if run_span and run_span[1] > 0 else None),
    }
    control = {
        "commands_by_tag": {str(k): v for k, v in sorted(commands_by_tag.items())},
        "sessions": len(commands_by_tag),
        "in_charge": in_charge,
        "handovers": handovers[:100],
        "handover_count": len(handovers),
        "alarms": alarms,
        "alarm_t": alarm_t[:100],
        "collisions": collisions,
        "control_frames": control_frames,
        "ignored_commands": ignored_commands,
        # each time a session not in charge started commanding, and the alarm's delay after
        # its first command (None: no alarm followed)
        "second_sessions": second[:100],
        # who drove each interval the valve applied an ECU's command (PLANT_APPLIED against
        # the commands on the bus): one controller in charge <=> switches <= handovers
        "applied_by_tag": {str(k): v for k, v in sorted(applied_by.items())},
        "applied_switches": applied_switches,
        "applied_unattributed": applied_unknown,
    }
    security = {"events": reported, "events_total": reported_total,
                "in_log": {**ids.summary(), "first": seen_events}}
    return DecodedLog(cols, timing, frames, ecu, drills, control, security)


def log_to_columns(path: str | Path) -> dict[str, np.ndarray]:
    """Just the per-tick columns of :func:`decode_bus_log`."""
    return decode_bus_log(path).cols


def _changes(v: np.ndarray) -> list[int]:
    """Indices where ``v`` takes a new value (index 0 if nonzero)."""
    out = [0] if v.size and v[0] != 0.0 else []
    out += [int(i) for i in np.flatnonzero(v[1:] != v[:-1]) + 1]
    return out


def scenario_from_columns(cols: dict[str, np.ndarray], name: str = "bus-log",
                          seed: int = 0) -> Scenario:
    """A scenario that describes a decoded log: the reference steps of ``rpm_ref`` and one fault
    entry per change of a true fault level (onset at that tick, magnitude the new level), so
    logs without a scenario file (drills, hand-made runs) get metrics too."""
    n = len(cols["t"])
    t = cols["t"] - cols["t"][0] if n else cols["t"]
    ref = cols["rpm_ref"]
    steps: list[tuple[float, float]] = []
    if n and np.isfinite(ref).any():
        steps = [(0.0, float(ref[0]))] + [(round(float(t[i]), 6), float(ref[i]))
                                         for i in np.flatnonzero(ref[1:] != ref[:-1]) + 1]
    steps = [(tt, r) for tt, r in steps if 0.0 < r < 60000.0] or [(0.0, 27000.0)]
    steps[0] = (0.0, steps[0][1])
    faults: list[Fault] = []
    for target in ("actuator", *SENSORS):
        col = "beta_true" if target == "actuator" else f"bias_true_{target}"
        v = np.nan_to_num(cols[col])
        for i in _changes(v):
            mag = float(v[i])
            if target == "actuator":
                faults.append(Fault(target=target, kind="loss", onset_s=round(float(t[i]), 6),
                                    magnitude=min(max(mag, 0.0), 1.0)))
            else:
                faults.append(Fault(target=target, kind="bias", onset_s=round(float(t[i]), 6),
                                    magnitude=min(max(mag, -MAX_BIAS), MAX_BIAS)))
    faults.sort(key=lambda f: f.onset_s)
    return Scenario(name=name, description="reconstructed from a bus log",
                    duration_s=max(n, 1) * TS, seed=seed, reference=Reference(rpm=steps),
                    faults=faults)
