"""The live view of a bus carrying the turbojet frames: a pure state and its rendering.

:class:`MonitorState` takes frames that passed the wire checks (:class:`~turbojet_shared.wire.
codec.Parser`: length, CRC, SecOC MAC and freshness, counter) and keeps what an operator reads:
speed and reference, fuel commanded and applied, the ECU's mode and limiter, the faults it has
named with their estimates, the truth the plant publishes, timing percentiles (HdrHistograms of
the ``ECU_TIMING``/``PLANT_TIMING`` fields) and the frame counts by cause. :func:`render`
turns it into a rich renderable; ``turbojet monitor`` (:mod:`turbojet.commands.monitor`)
feeds it from a live bus or a log. No I/O here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from ecu.protection import Limiter
from ecu.status import Isolated, Mode
from plant_sim.frames import Applied
from turbojet_shared.model import SENSORS
from turbojet_shared.timing import UsHistogram
from turbojet_shared.wire.ids import EVENT_MESSAGES, decode_event
from turbojet_shared.wire.view import CONTROLLERS, HEALTH_SIGNALS

__all__ = ["MonitorState", "render", "render_text"]

UNITS = {"RPM": "rpm", "P2": "hPa", "T2": "degC", "P4": "hPa", "T4": "degC"}
_SENS_SIG = {f"PLANT_SENS_{s}": (s, sig) for s, sig in zip(SENSORS, ("Rpm", "P2", "T2", "P4",
                                                                    "T4"))}


@dataclass
class MonitorState:
    """What the monitor shows; :meth:`add` one checked frame at a time."""

    t: float = 0.0
    tick: int | None = None
    sensors: dict[str, float] = field(default_factory=dict)
    rpm_true: float | None = None
    rpm_ref: float | None = None
    fuel_cmd: float | None = None
    cmd_valid: bool = True
    fuel_applied: float | None = None
    applied_source: str = "-"
    mode: str = "-"
    limiter: str = "-"
    act_detected: bool = False
    sens_detected: bool = False
    isolated: str = "NONE"
    beta_hat: float = 0.0
    beta_true: float = 0.0
    bias_true: dict[str, float] = field(default_factory=dict)
    bias_glr: dict[str, float] = field(default_factory=dict)
    bias_pam: dict[str, float] = field(default_factory=dict)
    sensor_fd: str = "glr"
    controller: str = "-"
    ftc: bool = True
    saturated: bool = False
    achievable_rpm: float | None = None
    sensors_failed: int = 0
    #: ECU_HEALTH: estimated component health (None: the ECU estimates none), degradation
    health: dict[str, float] | None = None
    degraded: bool = False
    t4_true: float | None = None
    surge_margin: float | None = None
    fail_safe: bool = False
    drill_active: bool = False
    #: PLANT_CONTROL: the ECU SessionTag the valve obeys, the second-controller alarm
    in_charge: int | None = None
    control_alarm: bool = False
    collision: bool = False
    ecu_state: str = "-"
    plant_state: str = "-"
    events: list[str] = field(default_factory=list)
    timing: dict[str, UsHistogram] = field(default_factory=lambda: {
        k: UsHistogram() for k in ("ecu lateness", "sample->command", "ECU compute",
                                   "plant lateness", "command->apply")})
    saturated_fields: int = 0
    frames: int = 0
    #: *_SECURITY_EVENT frames heard (qualified MAC/freshness failures a process reported)
    security_events: int = 0

    def add(self, name: str, sg: dict[str, Any], t: float) -> None:
        """One frame that passed the checks (decoded signals), received at ``t``."""
        self.t = t
        self.frames += 1
        if name in _SENS_SIG:
            s, sig = _SENS_SIG[name]
            self.sensors[s] = float(sg[sig])
            self.tick = int(sg["Tick"])
            self.fail_safe = bool(sg["FailSafe"])
            self.drill_active = bool(sg["DrillActive"])
        elif name == "PLANT_APPLIED":
            self.fuel_applied = float(sg["FuelApplied"])
            self.applied_source = _name(Applied, sg["Source"])
        elif name == "ECU_FUEL_CMD":
            self.fuel_cmd = float(sg["FuelCmd"])
            self.cmd_valid = bool(sg["CmdValid"])
        elif name == "ECU_STATUS":
            self._status(sg)
        elif name == "ECU_ACT_FD":
            self.beta_hat = float(sg["BetaHat"])
        elif name == "ECU_PROTECT":
            self.limiter = _name(Limiter, sg["Limiter"])
            self.saturated = bool(sg["Saturated"])
            self.achievable_rpm = float(sg["AchievableRpm"]) or None
            self.sensors_failed = int(sg["SensorsFailed"])
        elif name == "ECU_HEALTH":
            self.health = ({s: float(sg[s]) for s in HEALTH_SIGNALS} if sg["HealthValid"]
                           else None)
            if bool(sg["Degraded"]) and not self.degraded:
                self._event("engine DEGRADED (component health beyond its level)")
            self.degraded = bool(sg["Degraded"])
        elif name.startswith("ECU_GLR_"):
            self.bias_glr[name[8:]] = float(sg["BiasHat"])
        elif name.startswith("ECU_PAM_"):
            self.bias_pam[name[8:]] = float(sg["BiasHat"])
        elif name == "ECU_TIMING":
            self._timing(sg, (("ecu lateness", "Lateness"), ("sample->command", "Latency"),
                              ("ECU compute", "Compute")), step=bool(sg["ComputeUs"]))
        elif name == "PLANT_TIMING":
            self._timing(sg, (("plant lateness", "Lateness"), ("command->apply", "Apply")))
        elif name == "PLANT_TRUTH_RPM":
            self.rpm_true = float(sg["RpmTrue"])
        elif name == "PLANT_TRUTH_FAULT_A":
            self.beta_true = float(sg["BetaTrue"])
            self.bias_true.update(RPM=float(sg["BiasRPM"]), P2=float(sg["BiasP2"]))
        elif name == "PLANT_TRUTH_FAULT_B":
            self.bias_true.update(T2=float(sg["BiasT2"]), P4=float(sg["BiasP4"]),
                                  T4=float(sg["BiasT4"]))
        elif name == "PLANT_TRUTH_ENGINE":
            self.t4_true = float(sg["T4True"])
            self.surge_margin = float(sg["SurgeMargin"]) if sg["ComponentModel"] else None
        elif name in ("ECU_HEARTBEAT", "PLANT_HEARTBEAT"):
            state = ("INIT", "RUNNING", "STOPPING", "FAULT")[int(sg["State"]) & 3]
            if name == "ECU_HEARTBEAT":
                self.ecu_state = state
            else:
                self.plant_state = state
        elif name == "PLANT_CONTROL":
            self._control(sg)
        elif name in EVENT_MESSAGES:
            self.security_events += 1
            reason, message = decode_event(sg)
            what = {"mac": "MAC", None: f"kind {int(sg['Kind'])}"}.get(reason, reason)
            self._event(f"SECURITY EVENT ({EVENT_MESSAGES[name]}): {what} failures on {message} "
                        f"({int(sg['Failures'])} so far, event {int(sg['Events'])})")
        elif name == "PLANT_DRILL_ACK":
            self._event(f"drill ack {('ACCEPTED', 'REFUSED_DRILLS_DISABLED', 'REFUSED_NOT_ARMED', 'REFUSED_INVALID')[int(sg['Result']) & 3]}")

    def _status(self, sg: dict[str, Any]) -> None:
        mode = _name(Mode, sg["Mode"])
        if mode != self.mode and self.mode != "-":
            self._event(f"mode {self.mode} -> {mode}")
        self.mode = mode
        self.rpm_ref = float(sg["RpmRef"])
        isolated = _name(Isolated, sg["Isolated"])
        if isolated != self.isolated and isolated != "NONE":
            self._event(f"isolated {isolated}")
        self.isolated = isolated
        self.act_detected = bool(sg["ActFaultDetected"])
        self.sens_detected = bool(sg["SensFaultDetected"])
        self.sensor_fd = "pam" if int(sg["SensorFdMethod"]) else "glr"
        code = int(sg.get("Controller", -1))
        self.controller = (CONTROLLERS[code].upper().replace("-", "_")  # the DBC's names
                           if 0 <= code < len(CONTROLLERS) else str(code))
        self.ftc = bool(sg.get("FtcEnabled", 1))

    def _control(self, sg: dict[str, Any]) -> None:
        tag = int(sg["InCharge"]) or None
        if self.in_charge is not None and tag != self.in_charge:
            self._event(f"control handed over: ECU tag {self.in_charge} -> {tag}")
        if sg["Alarm"] and not self.control_alarm:
            self._event(f"SECOND CONTROLLER: ECU tag {int(sg['Other'])} refused, "
                        f"tag {tag} in charge")
        if sg["Collision"] and not self.collision:
            self._event(f"SESSION TAG COLLISION: two ECUs share tag {tag}, neither obeyed")
        self.in_charge = tag
        self.control_alarm, self.collision = bool(sg["Alarm"]), bool(sg["Collision"])

    def _timing(self, sg: dict[str, Any], pairs, step: bool = True) -> None:
        for key, sig in pairs:
            if key in ("sample->command", "ECU compute") and not step:
                continue  # a hold batch carries no step
            self.timing[key].record_us(float(sg[f"{sig}Us"]))
            self.saturated_fields += int(sg[f"{sig}Sat"])

    def _event(self, text: str) -> None:
        """An event, stamped with the sample time of the latest Tick (k x 10 ms)."""
        when = "t=   -   " if self.tick is None else f"t={self.tick * 0.01:8.2f}"
        self.events.append(f"{when} s  Tick {self.tick if self.tick is not None else '-'}  {text}")
        del self.events[:-6]

    def faults(self) -> list[tuple[str, str, str]]:
        """(what, estimate, truth) of every fault the ECU names or the plant has injected."""
        rows = []
        if self.act_detected or self.beta_true:
            rows.append(("actuator loss" + (" (detected)" if self.act_detected else ""),
                         f"beta_hat {self.beta_hat:+.3f}", f"beta {self.beta_true:.3f}"))
        est = self.bias_pam if self.sensor_fd == "pam" else self.bias_glr
        for s in SENSORS:
            named = self.isolated == s or bool(self.sensors_failed >> SENSORS.index(s) & 1)
            truth = self.bias_true.get(s, 0.0)
            if named or truth:
                rows.append((f"{s} bias" + (" (isolated)" if self.isolated == s else "")
                             + (" FAILED" if self.sensors_failed >> SENSORS.index(s) & 1
                                else ""),
                             f"{self.sensor_fd} {est.get(s, 0.0):+.4f}", f"{truth:+.4f}"))
        return rows


def _name(enum: type, value: Any) -> str:
    """The enum member's name of a decoded code (the number itself if it has none)."""
    try:
        return enum(int(value)).name
    except ValueError:
        return str(int(value))


def _f(v: float | None, fmt: str = ".1f") -> str:
    return "-" if v is None else format(v, fmt)


def render(state: MonitorState, counts: dict[str, Any], source: str):
    """The dashboard as a rich renderable (tables in a group)."""
    from rich.console import Group
    from rich.table import Table

    st = state
    head = Table.grid(padding=(0, 2))
    cells = [f"[b]{source}[/b]", f"Tick {st.tick if st.tick is not None else '-'}",
             f"ECU {st.ecu_state}", f"plant {st.plant_state}",
             "[red]FAIL-SAFE[/red]" if st.fail_safe else "",
             "[yellow]drill active[/yellow]" if st.drill_active else "",
             f"[red]{st.security_events} security event(s)[/red]" if st.security_events else "",
             "[red]TWO CONTROLLERS[/red]" if st.control_alarm
             else "[red]TAG COLLISION[/red]" if st.collision
             else f"valve obeys ECU tag {st.in_charge}" if st.in_charge else ""]
    # no empty cells: rich measures a grid's empty last column narrower than it renders it,
    # and the snapshot's natural width then wraps the source
    head.add_row(*(c for c in cells if c))
    eng = Table(title="engine", show_header=True, expand=False)
    eng.add_column("", justify="left", no_wrap=True)
    for col in ("measured", "true", "reference"):
        eng.add_column(col, justify="right", no_wrap=True)
    eng.add_row("RPM [rpm]", _f(st.sensors.get("RPM")), _f(st.rpm_true), _f(st.rpm_ref))
    for s in SENSORS[1:]:
        eng.add_row(f"{s} [{UNITS[s]}]", _f(st.sensors.get(s)),
                    _f(st.t4_true) if s == "T4" else "", "")
    eng.add_row("fuel [g/s]", f"cmd {_f(st.fuel_cmd, '.2f')}" + ("" if st.cmd_valid else " (hold)"),
                f"applied {_f(st.fuel_applied, '.2f')}", st.applied_source)
    eng.add_row("surge margin", "", _f(st.surge_margin, ".3f"), "K_p > 1")
    ecu = Table(title="ECU", show_header=False)
    ecu.add_column("k")
    ecu.add_column("v")
    ecu.add_row("mode", f"[b]{st.mode}[/b]")
    ecu.add_row("limiter", st.limiter + ("  [yellow]SATURATED[/yellow]" if st.saturated else ""))
    ecu.add_row("achievable", _f(st.achievable_rpm, ".0f") + " rpm")
    ecu.add_row("controller", st.controller + ("" if st.ftc else "  (FTC off)"))
    ecu.add_row("sensor FD", st.sensor_fd)
    ecu.add_row("health", "-" if st.health is None else
                " ".join(f"{k} {100 * v:+.2f}%" for k, v in st.health.items())
                + ("  [yellow]DEGRADED[/yellow]" if st.degraded else ""))
    fl = Table(title="faults named / injected", show_header=True)
    for col in ("fault", "estimate", "truth"):
        fl.add_column(col)
    rows = st.faults()
    for r in rows or [("none", "", "")]:
        fl.add_row(*r)
    tm = Table(title="timing [us]", show_header=True)
    for col in ("", "n", "p50", "p99", "p99.9", "max"):
        tm.add_column(col, justify="right")
    for key, h in st.timing.items():
        s = h.summary()
        tm.add_row(key, str(s["n"]), *(("-" if s[k] is None else str(s[k]))
                                       for k in ("p50", "p99", "p999", "max")))
    fr = Table(title="frames", show_header=True)
    for col in ("received", "accepted", "rejected by cause"):
        fr.add_column(col)
    rej = counts.get("rejected", {})
    fr.add_row(str(counts.get("rx", 0)), str(counts.get("accepted", 0)),
               ", ".join(f"{k} {v}" for k, v in rej.items() if v) or "none")
    ev = Table(title="events", show_header=False)
    ev.add_column("e")
    for e in st.events or ["-"]:
        ev.add_row(e)
    top = Table.grid(padding=(0, 1))
    top.add_row(eng, ecu)
    mid = Table.grid(padding=(0, 1))
    mid.add_row(fl, tm)
    return Group(head, top, mid, fr, ev)


def render_text(state: MonitorState, counts: dict[str, Any], source: str,
                width: int = 110) -> str:
    """One frame of the dashboard as plain text (``--snapshot``), never cropped.

    ``width`` is the width to fit in; a frame whose natural width is larger (long timing
    figures from a loaded host, a long log path) is rendered at its natural width instead of
    squeezing columns into wrapped or ellipsised cells. Nothing comes from the terminal: no
    tty; with width and height both given rich reads neither ``COLUMNS`` nor ``LINES``.
    """
    from rich.console import Console
    from rich.measure import Measurement

    def console(w: int) -> Console:
        return Console(width=w, height=_TALL, record=True, color_system=None,
                       force_terminal=False, force_jupyter=False, file=_Null())

    renderable = render(state, counts, source)
    probe = console(_WIDE)
    natural = Measurement.get(probe, probe.options, renderable).maximum
    out = console(max(int(width), natural))
    out.print(renderable, crop=False)
    return out.export_text()


#: The probe's width and every snapshot's height: far beyond any frame of the dashboard.
_WIDE = 10_000
_TALL = 10_000


class _Null:
    def write(self, _text: str) -> int:
        return 0

    def flush(self) -> None:
        pass
