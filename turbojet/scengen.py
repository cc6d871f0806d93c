"""Seeded random scenarios for fault diagnosis that generalises ("a real engine").

:func:`random_scenario` draws one :class:`~turbojet_shared.scenario.Scenario` from a seed: a
reference over the envelope, a sequence of fault events, and the plant's conditions (component
health, fuel system and sensor lags). Pure: the same seed and arguments give the same scenario,
every draw comes from ``numpy.random.default_rng``; nothing is read from disk or the clock.

What is drawn (every range is a field of :class:`GenSpec`; :data:`SPEC` is the default):

* **reference** (``interpolate = true``): a first hold of 3-6 s (the ECU learns its health
  baseline over the first 3 s), then transitions to a new speed uniform in 19 000 ... 29 000 rpm
  (at least 300 rpm away), each a **step** (two points 0.01 s apart; probability 0.4) or a
  **ramp** at 200-3 000 rpm/s, each followed by a **hold** of 1-6 s, to the end of the run.
* **faults**: 0-3 *events*, the first at >= 5 s, then 3-12 s apart (after the end of a drift
  or a stuck valve), none later than 2 s before the end. An event is one of (weights in
  ``GenSpec.event_weights``):

  - ``onset``: an abrupt actuator loss (5-50 %; 3 in 10) or sensor bias (+-0.5-3 % of
    nominal) on a sensor drawn uniformly;
  - ``pair``: an actuator loss and a sensor bias in the same tick;
  - ``drift``: a bias (or, one in five, a loss) reached linearly over ``ramp_s`` 5-30 s;
  - ``level``: the active bias or loss changes level (e.g. 2 % -> 1 %, or x1.5-2 up);
  - ``clear``: an active fault goes (magnitude 0; a stuck one is released);
  - ``other``: a sensor ``gain`` error (+-1-3 %), a ``stuck`` sensor, extra sensor ``noise``
    (0.2-1 % of nominal), a ``stuck`` valve (released 1-4 s later) or a valve ``rate_limit``
    (30-300 g/s per s) -- each about 1/5 of the ``other`` weight, lower than the main kinds.

  At most one sensor and one actuator fault are active at a time (the supervisor isolates one
  sensor: two concurrent sensor faults are a different test); an event that needs an active
  fault and finds none becomes an ``onset``; one that needs a free target and finds none a
  ``level`` change or a ``clear``. The magnitudes sit above the documented floors
  (:data:`DETECTION_FLOORS`, docs/fd.md "What each method sees") for the GLR; biases below 1 %
  are under PAM's floor, on purpose (the benchmark counts them apart).
* **plant**: health -- each of etac, flowc, etat, flowt uniform in +-3 %, and (half the runs) a
  drift of up to +-3 % per hour; lags -- fuel system lag 0-60 ms and transport delay 0-10 ms,
  T4 thermocouple 0-1 s, P2/P4 transducers 0-10 ms.

Profiles (:data:`PROFILES`) isolate one perturbation so that a failing property can be traced:
``mixed`` (all), ``faults-only`` (healthy plant, no lags), ``wear-only`` (no faults, no lags),
``lags-only`` (no faults, healthy), ``nominal`` (references only). The reference, the faults and
the plant are drawn from three independent streams of the seed, so seed 7's faults are the same
in ``mixed`` and ``faults-only`` and its reference the same in every profile.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from turbojet_shared.model import SENSORS
from turbojet_shared.scenario import Fault, PlantConditions, Reference, Scenario

__all__ = [
    "DETECTION_FLOORS",
    "PROFILES",
    "SPEC",
    "STATED_DELAY_S",
    "GenSpec",
    "random_faults",
    "random_plant",
    "random_reference",
    "random_scenario",
]

#: Smallest change each method detects and isolates in every run (docs/fd.md, "What each method
#: sees"): fraction of nominal for a sensor bias, of the fuel effectiveness for the actuator.
DETECTION_FLOORS = {"glr": {"actuator": 0.015, "sensor": 0.003},
                    "pam": {"actuator": 0.015, "sensor": 0.010}}
#: Detection and isolation delays the acceptance over the envelope states (docs/fd.md).
STATED_DELAY_S = {"actuator": 0.10, "sensor": 0.20}

OTHER_KINDS = (("sensor", "gain"), ("sensor", "stuck"), ("sensor", "noise"),
               ("actuator", "stuck"), ("actuator", "rate_limit"))


@dataclass(frozen=True)
class GenSpec:
    """The ranges :func:`random_scenario` draws from (module docstring)."""

    envelope_rpm: tuple[float, float] = (19000.0, 29000.0)
    first_hold_s: tuple[float, float] = (3.0, 6.0)
    hold_s: tuple[float, float] = (1.0, 6.0)
    ramp_rate_rpm_s: tuple[float, float] = (200.0, 3000.0)
    p_step: float = 0.4
    step_dt_s: float = 0.01
    min_change_rpm: float = 300.0

    events: tuple[int, int] = (0, 3)
    first_onset_s: float = 5.0
    event_gap_s: tuple[float, float] = (3.0, 12.0)
    end_margin_s: float = 2.0
    event_weights: dict[str, float] = field(default_factory=lambda: {
        "onset": 0.25, "pair": 0.12, "drift": 0.15, "level": 0.15, "clear": 0.18,
        "other": 0.15})
    bias: tuple[float, float] = (0.005, 0.03)
    loss: tuple[float, float] = (0.05, 0.50)
    drift_ramp_s: tuple[float, float] = (5.0, 30.0)
    p_loss_drift: float = 0.2
    p_loss_onset: float = 0.3
    gain: tuple[float, float] = (0.01, 0.03)
    noise: tuple[float, float] = (0.002, 0.01)
    rate_limit: tuple[float, float] = (30.0, 300.0)
    valve_stuck_s: tuple[float, float] = (1.0, 4.0)

    health: float = 0.03
    health_drift_per_h: float = 0.03
    p_health_drift: float = 0.5
    fuel_lag_s: tuple[float, float] = (0.0, 0.06)
    fuel_delay_s: tuple[float, float] = (0.0, 0.01)
    t4_lag_s: tuple[float, float] = (0.0, 1.0)
    p_lag_s: tuple[float, float] = (0.0, 0.01)


SPEC = GenSpec()
#: profile -> (faults, wear, lags)
PROFILES: dict[str, tuple[bool, bool, bool]] = {
    "mixed": (True, True, True),
    "faults-only": (True, False, False),
    "wear-only": (False, True, False),
    "lags-only": (False, False, True),
    "nominal": (False, False, False),
}
_STREAM = {"reference": 0, "faults": 1, "plant": 2}


def _rng(seed: int, stream: str) -> np.random.Generator:
    return np.random.default_rng([seed, _STREAM[stream]])


def _u(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    return float(rng.uniform(*lo_hi))


def random_reference(seed: int, duration_s: float, spec: GenSpec = SPEC) -> Reference:
    """Steps, ramps and holds over the envelope (module docstring), ``interpolate=True``."""
    rng = _rng(seed, "reference")
    lo, hi = spec.envelope_rpm
    r = round(_u(rng, (lo, hi)), 1)
    pts = [(0.0, r)]
    t = round(_u(rng, spec.first_hold_s), 2)
    while t < duration_s:
        new = r
        while abs(new - r) < spec.min_change_rpm:
            new = round(_u(rng, (lo, hi)), 1)
        if rng.random() < spec.p_step:
            dt = spec.step_dt_s
        else:
            dt = max(round(abs(new - r) / _u(rng, spec.ramp_rate_rpm_s), 2), spec.step_dt_s)
        pts += [(t, r), (round(t + dt, 2), new)]
        r = new
        t = round(t + dt + _u(rng, spec.hold_s), 2)
    return Reference(rpm=pts, interpolate=True)


def _bias(rng: np.random.Generator, spec: GenSpec) -> float:
    return round(float(rng.choice([-1.0, 1.0])) * _u(rng, spec.bias), 4)


def _loss(rng: np.random.Generator, spec: GenSpec) -> float:
    return round(_u(rng, spec.loss), 3)


def _new_level(rng: np.random.Generator, old: float, target: str, spec: GenSpec) -> float:
    """A level unlike ``old``: halved-ish (0.3-0.7x) or raised (1.5-2x), inside the ranges."""
    lo, hi = spec.loss if target == "actuator" else spec.bias
    sign = 1.0 if old >= 0 else -1.0
    for _ in range(20):
        f = _u(rng, (0.3, 0.7)) if rng.random() < 0.6 else _u(rng, (1.5, 2.0))
        new = min(max(abs(old) * f, lo), hi)
        if abs(new - abs(old)) >= 0.3 * abs(old):
            break
    return round(sign * new, 3 if target == "actuator" else 4)


def random_faults(seed: int, duration_s: float, spec: GenSpec = SPEC) -> list[Fault]:
    """The fault entries of 0-3 events (module docstring), sorted by onset."""
    rng = _rng(seed, "faults")
    n_events = int(rng.integers(spec.events[0], spec.events[1] + 1))
    last = duration_s - spec.end_margin_s
    kinds = list(spec.event_weights)
    w = np.array([spec.event_weights[k] for k in kinds])
    #: active faults: target -> {kind: level}
    active: dict[str, dict[str, float]] = {}
    out: list[Fault] = []
    t = spec.first_onset_s + _u(rng, (0.0, spec.event_gap_s[0]))
    for _ in range(n_events):
        t = round(t, 2)
        if t > last:
            break
        ev = kinds[int(rng.choice(len(kinds), p=w / w.sum()))]
        sensor_on = next((s for s in SENSORS if s in active), None)
        act_on = "actuator" in active
        rampable = [(tg, k) for tg, ks in active.items() for k in ks if k in ("loss", "bias")]
        if ev in ("level", "clear") and not active:
            ev = "onset"
        if ev == "level" and not rampable:
            ev = "clear"
        if ev == "pair" and (sensor_on or act_on):
            ev = "onset"
        if ev in ("onset", "drift", "other") and sensor_on and act_on:
            ev = "level" if rampable else "clear"
        busy_until = t
        if ev == "pair":
            a, b, s = _loss(rng, spec), _bias(rng, spec), str(rng.choice(SENSORS))
            out += [Fault(target="actuator", kind="loss", onset_s=t, magnitude=a),
                    Fault(target=s, kind="bias", onset_s=t, magnitude=b)]
            active["actuator"], active[s] = {"loss": a}, {"bias": b}
        elif ev in ("onset", "drift"):
            free = ([] if act_on else ["actuator"]) + ([] if sensor_on else list(SENSORS))
            loss_p = spec.p_loss_drift if ev == "drift" else spec.p_loss_onset
            if "actuator" in free and (len(free) == 1 or rng.random() < loss_p):
                target, kind, m = "actuator", "loss", _loss(rng, spec)
            else:
                target = str(rng.choice([s for s in free if s != "actuator"]))
                kind, m = "bias", _bias(rng, spec)
            ramp = 0.0
            if ev == "drift":
                ramp = round(min(_u(rng, spec.drift_ramp_s), last - t), 2)
                if ramp < spec.drift_ramp_s[0]:
                    ramp = 0.0  # no room for a drift this late: an abrupt onset
            out.append(Fault(target=target, kind=kind, onset_s=t, magnitude=m, ramp_s=ramp))
            active[target] = {kind: m}
            busy_until = t + ramp
        elif ev == "level":
            target, kind = rampable[int(rng.integers(len(rampable)))]
            m = _new_level(rng, active[target][kind], target, spec)
            out.append(Fault(target=target, kind=kind, onset_s=t, magnitude=m))
            active[target][kind] = m
        elif ev == "clear":
            target = sorted(active)[int(rng.integers(len(active)))]
            out += [Fault(target=target, kind=k, onset_s=t, magnitude=0.0)
                    for k in sorted(active.pop(target))]
        else:  # other
            choices = [(g, k) for g, k in OTHER_KINDS
                       if (g == "actuator" and not act_on) or (g == "sensor" and not sensor_on)]
            g, kind = choices[int(rng.integers(len(choices)))]
            target = "actuator" if g == "actuator" else str(rng.choice(SENSORS))
            if kind == "gain":
                m = round(float(rng.choice([-1.0, 1.0])) * _u(rng, spec.gain), 4)
            elif kind == "noise":
                m = round(_u(rng, spec.noise), 4)
            elif kind == "rate_limit":
                m = round(_u(rng, spec.rate_limit), 1)
            else:
                m = 1.0
            out.append(Fault(target=target, kind=kind, onset_s=t, magnitude=m))
            active[target] = {kind: m}
            if target == "actuator" and kind == "stuck":  # a frozen valve is released
                t_rel = round(t + _u(rng, spec.valve_stuck_s), 2)
                if t_rel < duration_s:
                    out.append(Fault(target=target, kind=kind, onset_s=t_rel, magnitude=0.0))
                active.pop(target)
                busy_until = t_rel
        t = busy_until + _u(rng, spec.event_gap_s)
    return sorted(out, key=lambda f: f.onset_s)


def random_plant(seed: int, *, wear: bool, lags: bool, spec: GenSpec = SPEC) -> PlantConditions:
    """Health and hardware dynamics (module docstring); what is off is set to none explicitly
    (a healthy engine, ideal hardware), so a profile does not depend on the plant's defaults."""
    rng = _rng(seed, "plant")
    health = {p: round(_u(rng, (-spec.health, spec.health)), 4)
              for p in ("etac", "flowc", "etat", "flowt")}
    drift = {p: round(_u(rng, (-spec.health_drift_per_h, spec.health_drift_per_h)), 4)
             for p in ("etac", "flowc", "etat", "flowt")}
    has_drift = rng.random() < spec.p_health_drift
    hw = {"fuel_lag_s": round(_u(rng, spec.fuel_lag_s), 3),
          "fuel_delay_s": round(_u(rng, spec.fuel_delay_s), 3),
          "t4_lag_s": round(_u(rng, spec.t4_lag_s), 3),
          "p_lag_s": round(_u(rng, spec.p_lag_s), 3)}
    return PlantConditions(
        health=health if wear else {},
        health_drift_per_h=drift if wear and has_drift else {},
        **(hw if lags else dict.fromkeys(hw, 0.0)))


def _describe(faults: list[Fault]) -> str:
    parts = []
    for f in faults:
        s = f"{f.onset_s:g}s {f.target} {f.kind} {f.magnitude:g}"
        parts.append(s + (f" ramp {f.ramp_s:g}s" if f.ramp_s else ""))
    return "; ".join(parts) or "no faults"


def random_scenario(seed: int, *, duration_s: float = 60.0, profile: str = "mixed",
                    spec: GenSpec = SPEC) -> Scenario:
    """One generated scenario (module docstring); its name carries the profile and the seed,
    its noise seed is ``seed``."""
    if profile not in PROFILES:
        raise ValueError(f"unknown profile {profile!r}: one of {', '.join(PROFILES)}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    with_faults, wear, lags = PROFILES[profile]
    faults = random_faults(seed, duration_s, spec) if with_faults else []
    plant = random_plant(seed, wear=wear, lags=lags, spec=spec)
    return Scenario(name=f"gen-{profile}-{seed}",
                    description=f"generated (turbojet.scengen, seed {seed}, {profile}): "
                                f"{_describe(faults)}",
                    duration_s=duration_s, seed=seed,
                    reference=random_reference(seed, duration_s, spec),
                    faults=faults, plant=plant)
