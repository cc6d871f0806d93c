"""Nonlinear component-level model (CLM) of the one-spool turbojet of Han (2023), Sec. 2.1-2.2.

The plant simulator's truth model. Seven states (paper Eq. 11), in the units of the ECU's
linear design model ``engine.toml`` (``turbojet_shared/data/``, formerly ``turbojet/data/``)::

    x = [RPM (rpm), P2 (hPa), T2 (degC), P3 (hPa), T3 (degC), P4 (hPa), T4 (degC)]

P2/T2 compressor exit (volume V2), P3/T3 burner exit = turbine inlet (V3), P4/T4 turbine exit
(V4); input: fuel flow (g/s). Components (docs/plant.md maps each to the paper's equations):

* inlet: total-pressure recovery (1.0 at SLS);
* compressor: generic analytic map (quarter-ellipse speed lines, power-law surge and choke
  lines, polytropic-efficiency island) scaled to the printed operating point; surge margin
  ``K_p = (W/PR)_op / (W/PR)_surge`` at the same corrected speed (Eq. 1), > 1 is safe;
* burner: energy balance with LHV and the burner efficiency from the aerodynamic load
  (Eq. 2-4), pressure loss proportional to the corrected flow squared;
* turbine: nozzle-like flow function that chokes, efficiency vs blade-speed ratio;
* convergent nozzle to ambient (choked or not) and thrust;
* rotor power balance (Eq. 8), mass and energy conservation in V2, V3, V4 (Eq. 9-10).

Gas: cp(T) of air (cubic fit) and of combustion products (air + FAR term), one gas constant.

Time stepping (:meth:`ComponentLevelModel.step`): the volume modes are 20-400 times faster than
the rotor and far faster than the 100 Hz sample, so the gas path is taken quasi-steady (the
singular-perturbation limit of the same ODE): a Newton iteration on (P2, P4) solves the
volumes' steady mass and energy equations for the current speed and fuel, warm-started from
the last solution, and the rotor speed is integrated with classic RK4 on that slow manifold.
:meth:`~ComponentLevelModel.derivatives` is the full 7-state ODE f(x, u);
:meth:`~ComponentLevelModel.linearize` differentiates it numerically.

Pure: no I/O after loading, no clock, no randomness.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Annotated

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

__all__ = [
    "OUTPUT_NAMES",
    "STATE_NAMES",
    "ClmError",
    "ClmOutputs",
    "ClmState",
    "ComponentLevelModel",
    "LinearPoint",
    "default_clm_path",
    "load_clm",
]

STATE_NAMES = ("RPM", "P2", "T2", "P3", "T3", "P4", "T4")
OUTPUT_NAMES = ("RPM", "P2", "T2", "P4", "T4")
OUTPUT_STATES = (0, 1, 2, 5, 6)

_K0 = 273.15  # degC -> K
_HPA = 100.0  # hPa -> Pa
_T_STD = 288.15  # K, reference of corrected flow and speed
_P_STD = 101325.0  # Pa
_OMEGA2 = (2.0 * math.pi / 60.0) ** 2  # (rad/s per rpm)^2, paper Eq. 8
_NUMERIC = (ValueError, ZeroDivisionError, OverflowError)
#: component health parameters (:meth:`ComponentLevelModel.set_health`)
HEALTH_PARAMS = ("etac", "flowc", "etat", "flowt")
_MAX_SUBSTEPS = 50_000  # step() integrates at most this many sub-steps (1000 s at 20 ms)


class ClmError(ValueError):
    """Bad CLM data (names the file and field) or an unreachable steady state."""


# --------------------------------------------------------------------------------------------
# Data file schema (plant_sim/data/clm.toml; every key is commented there)
# --------------------------------------------------------------------------------------------

Pos = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNeg = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
Finite = Annotated[float, Field(allow_inf_nan=False)]
Frac = Annotated[float, Field(gt=0.0, lt=1.0, allow_inf_nan=False)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class AmbientCfg(_Strict):
    p_hpa: Pos
    t_degc: Annotated[float, Field(gt=-100.0, lt=100.0, allow_inf_nan=False)]


class DesignCfg(_Strict):
    rpm: Pos
    p2_hpa: Pos
    t2_degc: Finite
    p3_hpa: Pos
    t3_degc: Finite
    p4_hpa: Pos
    t4_degc: Finite
    fuel_gps: Pos

    @model_validator(mode="after")
    def _order(self) -> DesignCfg:
        if not self.p2_hpa > self.p3_hpa > self.p4_hpa:
            raise ValueError("need p2_hpa > p3_hpa > p4_hpa (compressor exit > turbine in > out)")
        if not self.t3_degc > self.t4_degc > self.t2_degc:
            raise ValueError("need t3_degc > t4_degc > t2_degc")
        return self


class GasCfg(_Strict):
    r: Pos
    t_ref_k: Pos
    cp_air: Annotated[list[Finite], Field(min_length=4, max_length=4)]
    cp_t_range_k: Annotated[list[Pos], Field(min_length=2, max_length=2)]
    cp_far: Annotated[list[Finite], Field(min_length=2, max_length=2)]
    lhv: Pos
    far_stoich: Frac

    @model_validator(mode="after")
    def _cp(self) -> GasCfg:
        lo, hi = self.cp_t_range_k
        if not lo < hi:
            raise ValueError("cp_t_range_k must be [low, high] with low < high")
        c = self.cp_air
        for t in np.linspace(lo, hi, 50):
            cp = c[0] + t * (c[1] + t * (c[2] + t * c[3]))
            if not 800.0 < cp < 1600.0:
                raise ValueError(f"cp_air gives cp = {cp:.1f} J/(kg K) at {t:.0f} K")
        return self


class InletCfg(_Strict):
    pressure_recovery: Annotated[float, Field(gt=0.5, le=1.0, allow_inf_nan=False)]


class CompressorCfg(_Strict):
    surge_pr: Annotated[float, Field(gt=1.0, allow_inf_nan=False)]
    surge_pr_exp: Pos
    surge_flow: Pos
    surge_flow_exp: Pos
    choke_flow: Pos
    choke_flow_exp: Pos
    choke_slope: Frac
    y_linear: Frac
    y_design: Frac
    eta_peak: Frac
    eta_speed_peak: Pos
    eta_speed_curv: NonNeg
    eta_y_peak: Finite
    eta_y_curv: NonNeg
    eta_min: Frac

    @model_validator(mode="after")
    def _shape(self) -> CompressorCfg:
        if not self.choke_flow > self.surge_flow:
            raise ValueError("choke_flow must exceed surge_flow")
        if not self.y_design < self.y_linear:
            raise ValueError("y_design must be below y_linear (design point right of surge)")
        return self


class BurnerCfg(_Strict):
    eta_design: Frac
    omega_p_exp: Pos
    omega_t_k: Pos
    eta_omega_exp: Pos
    lean_far: Frac
    rich_far: Frac
    eta_flameout: Frac

    @model_validator(mode="after")
    def _limits(self) -> BurnerCfg:
        if not self.lean_far < self.rich_far:
            raise ValueError("lean_far must be below rich_far")
        return self


class TurbineCfg(_Strict):
    choke_er: Annotated[float, Field(gt=1.05, allow_inf_nan=False)]
    gas_k: Annotated[float, Field(gt=1.05, lt=1.67, allow_inf_nan=False)]
    flow_speed_coef: Annotated[float, Field(gt=-1.0, lt=1.0, allow_inf_nan=False)]
    eta_peak: Frac
    nu_opt: Pos
    eta_nu_curv: NonNeg
    eta_min: Frac


class NozzleCfg(_Strict):
    velocity_coef: Annotated[float, Field(gt=0.5, le=1.0, allow_inf_nan=False)]


class RotorCfg(_Strict):
    inertia: Pos
    rpm_max: Pos
    #: the 'clm-physical' variant's inertia (load_clm(rotor="physical")); None: no such variant
    physical_inertia: Pos | None = None


class VolumesCfg(_Strict):
    v2: Pos
    v3: Pos
    v4: Pos


class SolverCfg(_Strict):
    tol: Annotated[float, Field(gt=0.0, lt=1e-4, allow_inf_nan=False)]
    max_iter: Annotated[int, Field(ge=3, le=200)]
    fd_rel: Annotated[float, Field(gt=1e-12, lt=1e-3, allow_inf_nan=False)]
    max_substep_s: Pos
    min_speed: Frac


class ClmConfig(_Strict):
    name: str
    ambient: AmbientCfg
    design: DesignCfg
    gas: GasCfg
    inlet: InletCfg
    compressor: CompressorCfg
    burner: BurnerCfg
    turbine: TurbineCfg
    nozzle: NozzleCfg
    rotor: RotorCfg
    volumes: VolumesCfg
    solver: SolverCfg


def default_clm_path() -> Path:
    """``plant_sim/data/clm.toml`` of the installed package."""
    return Path(str(resources.files("plant_sim") / "data" / "clm.toml"))


def read_clm_config(path: str | Path) -> ClmConfig:
    """Parse and validate a CLM data file; :class:`ClmError` names the file and the field."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            raw = tomllib.load(fh)
    except OSError as exc:
        raise ClmError(f"{path}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ClmError(f"{path}: not valid TOML: {exc}") from None
    try:
        return ClmConfig.model_validate(raw)
    except ValidationError as exc:
        msgs = []
        for err in exc.errors():
            loc = ".".join(str(p) for p in err["loc"]) or "(top level)"
            msgs.append(f"field {loc}: {err['msg']}")
        raise ClmError(f"{path}: " + "; ".join(msgs)) from None


def load_clm(path: str | Path | None = None, *, rotor: str = "design") -> ComponentLevelModel:
    """Load a CLM data file (default :func:`default_clm_path`), calibrate, return the model.

    ``rotor``: "design" (``rotor.inertia``, the light rotor that places the paper's pole) or
    "physical" (``rotor.physical_inertia``, a rotor of this engine's size; docs/plant.md
    "Rotor inertia"). Raises :class:`ClmError` naming the file and the field on bad data,
    including data whose design point cannot be calibrated (e.g. a power balance that does not
    close), and for a physical rotor the file does not give.
    """
    p = Path(path) if path is not None else default_clm_path()
    cfg = read_clm_config(p)
    if rotor == "physical":
        j = cfg.rotor.physical_inertia
        if j is None:
            raise ClmError(f"{p}: rotor.physical_inertia is not given (the 'clm-physical' "
                           "variant needs it)")
        cfg = cfg.model_copy(update={"rotor": cfg.rotor.model_copy(update={"inertia": j})})
    elif rotor != "design":
        raise ClmError(f"unknown rotor {rotor!r} (design or physical)")
    return ComponentLevelModel(cfg, source=str(p) if rotor == "design" else f"{p} (physical rotor)")


# --------------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ClmState:
    """Rotor speed (rpm) and the warm start of the quasi-steady gas path, P2 and P4 (hPa).

    The pressures are the Newton unknowns of the gas path: any positive values are a valid
    start (the solver refines them); :meth:`ComponentLevelModel.state_at` gives good ones.
    """

    rpm: float
    p2: float
    p4: float


@dataclass(slots=True)
class ClmOutputs:
    """One evaluation of the model (absolute values; ``x`` in engine.toml units)."""

    x: np.ndarray  # (7,) [RPM, P2, T2, P3, T3, P4, T4]: rpm, hPa, degC
    surge_margin: float  # K_p (paper Eq. 1), > 1 safe
    thrust_N: float
    air_flow: float  # kg/s through the compressor
    converged: bool  # every gas-path Newton of this evaluation converged
    iterations: int  # Newton corrections, summed over the solves of this evaluation
    surge: bool  # K_p <= 1
    flameout: bool  # FAR outside [burner.lean_far, rich_far] or eta_b below burner.eta_flameout
    overspeed: bool  # RPM above rotor.rpm_max (at the start or the end of the step)
    fuel_air_ratio: float = 0.0
    burner_efficiency: float = 0.0
    rpm_rate: float = 0.0  # rotor acceleration at the returned point, rpm/s

    @property
    def surge_margin_pct(self) -> float:
        """Surge margin as a percentage, ``100 (K_p - 1)``."""
        return 100.0 * (self.surge_margin - 1.0)


@dataclass(frozen=True, slots=True)
class LinearPoint:
    """dx' = A dx + B du, dy = C dx + D du about a steady state (paper Eq. 13-14)."""

    A: np.ndarray  # (7, 7), 1/s in engine.toml units
    B: np.ndarray  # (7,), state units per s per g/s
    C: np.ndarray  # (5, 7)
    D: np.ndarray  # (5,)
    x0: np.ndarray  # (7,) absolute
    u0: float  # g/s
    surge_margin: float
    thrust_N: float

    def poles(self) -> np.ndarray:
        """Eigenvalues of A, fastest first."""
        ev = np.linalg.eigvals(self.A)
        return ev[np.argsort(ev.real)]

    def rotor_pole(self) -> float:
        """Real part of the slowest eigenvalue of A (the rotor mode), rad/s."""
        return float(np.max(np.linalg.eigvals(self.A).real))

    def state_gain(self) -> np.ndarray:
        """Steady-state gain of the states per g/s, -A^-1 B."""
        return -np.linalg.solve(self.A, self.B)

    def output_gain(self) -> np.ndarray:
        """Steady-state gain of the outputs per g/s, C (-A^-1 B) + D."""
        return self.C @ self.state_gain() + self.D


# --------------------------------------------------------------------------------------------
# Gas properties
# --------------------------------------------------------------------------------------------


class _Gas:
    """Semi-perfect gas: cp(T, k) = cp_air(T) + k (a + b T), k = FAR / (1 + FAR).

    ``h`` has its datum at t_ref (the LHV reference) for air and products alike; ``s`` is the
    entropy function int cp/T dT (its datum cancels). Outside [lo, hi] cp is held constant.
    """

    __slots__ = (
        "a",
        "b",
        "bh",
        "c0",
        "c1",
        "c1h",
        "c2",
        "c2h",
        "c2t",
        "c3",
        "c3q",
        "c3t",
        "edge",
        "hi",
        "href0",
        "hreff",
        "lo",
        "r",
    )

    def __init__(self, g: GasCfg) -> None:
        self.c0, self.c1, self.c2, self.c3 = (float(v) for v in g.cp_air)
        self.c1h, self.c2t, self.c3q = self.c1 / 2.0, self.c2 / 3.0, self.c3 / 4.0
        self.c2h, self.c3t = self.c2 / 2.0, self.c3 / 3.0
        self.a, self.b = (float(v) for v in g.cp_far)
        self.bh = self.b / 2.0
        self.r = float(g.r)
        self.lo, self.hi = (float(v) for v in g.cp_t_range_k)
        self.href0, self.hreff = self._poly_h(g.t_ref_k)
        # at the edges: (T, h0, hf, s0, sf, cp0, cpf), the air and FAR parts
        self.edge = tuple((t, *self._poly_h(t), *self._poly_s(t), *self._poly_cp(t))
                          for t in (self.lo, self.hi))

    def _poly_h(self, t: float) -> tuple[float, float]:
        return (t * (self.c0 + t * (self.c1h + t * (self.c2t + t * self.c3q))),
                t * (self.a + self.bh * t))

    def _poly_s(self, t: float) -> tuple[float, float]:
        lt = math.log(t)
        return (self.c0 * lt + t * (self.c1 + t * (self.c2h + t * self.c3t)),
                self.a * lt + self.b * t)

    def _poly_cp(self, t: float) -> tuple[float, float]:
        return self.c0 + t * (self.c1 + t * (self.c2 + t * self.c3)), self.a + self.b * t

    def _outside(self, t: float, k: float) -> tuple[float, float, float]:
        te, h0, hf, s0, sf, cp0, cpf = self.edge[0 if t < self.lo else 1]
        cp = cp0 + k * cpf
        return (h0 + k * hf - self.href0 - k * self.hreff + cp * (t - te),
                s0 + k * sf + cp * math.log(t / te), cp)

    def h_cp(self, t: float, k: float) -> tuple[float, float]:
        """Enthalpy (J/kg, datum t_ref) and cp (J/(kg K)) at t (K)."""
        if self.lo <= t <= self.hi:
            return (t * (self.c0 + t * (self.c1h + t * (self.c2t + t * self.c3q)))
                    + k * t * (self.a + self.bh * t) - self.href0 - k * self.hreff,
                    self.c0 + t * (self.c1 + t * (self.c2 + t * self.c3))
                    + k * (self.a + self.b * t))
        h, _, cp = self._outside(t, k)
        return h, cp

    def s_cp(self, t: float, k: float) -> tuple[float, float]:
        """Entropy function int cp/T dT (J/(kg K)) and cp at t."""
        if self.lo <= t <= self.hi:
            lt = math.log(t)
            return (self.c0 * lt + t * (self.c1 + t * (self.c2h + t * self.c3t))
                    + k * (self.a * lt + self.b * t),
                    self.c0 + t * (self.c1 + t * (self.c2 + t * self.c3))
                    + k * (self.a + self.b * t))
        _, s, cp = self._outside(t, k)
        return s, cp

    def h(self, t: float, k: float) -> float:
        return self.h_cp(t, k)[0]

    def s(self, t: float, k: float) -> float:
        return self.s_cp(t, k)[0]

    def t_of_h(self, h: float, k: float, t: float) -> float:
        """Temperature of enthalpy h, Newton from the guess t (error < 1e-12 K on return)."""
        for _ in range(60):
            hh, cp = self.h_cp(t, k)
            dt = (hh - h) / cp
            t = t - dt if dt < 0.8 * t else 0.2 * t
            if -3e-5 < dt < 3e-5:
                return t
        raise ValueError("t_of_h did not converge")

    def t_of_s(self, s: float, k: float, t: float) -> float:
        """Temperature of entropy function s, Newton from the guess t."""
        for _ in range(60):
            ss, cp = self.s_cp(t, k)
            dt = (ss - s) * t / cp
            t = t - dt if dt < 0.8 * t else 0.2 * t
            if -3e-5 < dt < 3e-5:
                return t
        raise ValueError("t_of_s did not converge")


def _nozzle_psi(lpr: float, g: float) -> float:
    """Flow function m sqrt(R T0)/(A P0) of an isentropic nozzle at ln(P0/p) = lpr > 0."""
    return math.sqrt(2.0 * g / (g - 1.0)
                     * (math.exp(-2.0 / g * lpr) - math.exp(-(g + 1.0) / g * lpr)))


# --------------------------------------------------------------------------------------------
# The model
# --------------------------------------------------------------------------------------------
# Hot-path evaluations return plain tuples:
#   speed ctx: (rpm of the maps, n, dprs, ws, dw, wlin, slin, etan, 1/N or N/N_min^2)
#   front:     (m, pr, y, eta_c, t2, h2, p3, eta_b, far, k, t3, h3, s3, cp3, ws, dprs)
#   back:      (m_t, t4, h4, m_n, eta_t, gamma4, cp4)

Tup = tuple[float, ...]


class ComponentLevelModel:
    """The CLM calibrated from a :class:`ClmConfig`; build it with :func:`load_clm`."""

    def __init__(self, cfg: ClmConfig, *, source: str = "<config>") -> None:
        self.cfg = cfg
        self.source = source
        self.gas = _Gas(cfg.gas)
        self._setup()
        self._calibrate()
        self._build_operating_line()

    # -- calibration ---------------------------------------------------------------------------

    def _err(self, name: str, msg: str) -> ClmError:
        return ClmError(f"{self.source}: field {name}: {msg}")

    def _setup(self) -> None:
        """Copy the data into plain float attributes (the hot path reads only these)."""
        c, g = self.cfg, self.gas
        self.p_amb = c.ambient.p_hpa * _HPA
        self.t1 = c.ambient.t_degc + _K0
        self.p1 = self.p_amb * c.inlet.pressure_recovery
        self._inv_p1 = 1.0 / self.p1
        self._h1 = g.h(self.t1, 0.0)
        self._s1 = g.s(self.t1, 0.0)
        theta = self.t1 / _T_STD
        self._w_to_m = (self.p1 / _P_STD) / math.sqrt(theta)  # corrected -> actual flow
        self._n_per_rpm = 1.0 / (math.sqrt(theta) * c.design.rpm)
        cc, tc, bc, s = c.compressor, c.turbine, c.burner, c.solver
        self._c_pe, self._c_se, self._c_ce = cc.surge_pr_exp, cc.surge_flow_exp, cc.choke_flow_exp
        self._eps, self._ylin = cc.choke_slope, cc.y_linear
        self._c_npk, self._c_ncurv = cc.eta_speed_peak, cc.eta_speed_curv
        self._c_ypk, self._c_ycurv, self._c_etamin = cc.eta_y_peak, cc.eta_y_curv, cc.eta_min
        self._t_cf, self._t_nuopt = tc.flow_speed_coef, tc.nu_opt
        self._t_nucurv, self._t_etamin = tc.eta_nu_curv, tc.eta_min
        self._b_pexp, self._b_tk, self._b_eexp = bc.omega_p_exp, bc.omega_t_k, bc.eta_omega_exp
        self._lean, self._rich, self._eta_fo = bc.lean_far, bc.rich_far, bc.eta_flameout
        self._far_st, self._lhv = c.gas.far_stoich, c.gas.lhv
        self._cv = c.nozzle.velocity_coef
        self.rpm_max = c.rotor.rpm_max
        self._inv_ki = 1.0 / (_OMEGA2 * c.rotor.inertia)
        self._tol, self._max_iter, self._fd = s.tol, s.max_iter, s.fd_rel
        self._nmin, self._max_h = s.min_speed, s.max_substep_s
        # turbine flow function: equivalent nozzle of exponent gas_k evaluated at ER**a
        gk = tc.gas_k
        self._t_gk = gk
        self._t_lxc = gk / (gk - 1.0) * math.log((gk + 1.0) / 2.0)  # ln of its critical ratio
        self._t_a = self._t_lxc / math.log(tc.choke_er)
        self._t_psimax = _nozzle_psi(self._t_lxc, gk)
        self._lin = 2e-3  # ln-pressure-ratio below which flow functions are continued linearly
        self._t_glin = _nozzle_psi(self._lin, gk) / self._t_psimax

    def _comp_map(self, n: float, y: float) -> tuple[float, float]:
        """Unscaled compressor map (map units): corrected flow and polytropic efficiency."""
        cc = self.cfg.compressor
        ws = cc.surge_flow * n ** cc.surge_flow_exp
        dw = cc.choke_flow * n ** cc.choke_flow_exp - ws
        e = cc.choke_slope
        w = ws + dw * ((1.0 - e) * math.sqrt(1.0 - y * y) + e * (1.0 - y))
        eta = cc.eta_peak * (1.0 - cc.eta_speed_curv * (n - cc.eta_speed_peak) ** 2) \
            * (1.0 - cc.eta_y_curv * (y - cc.eta_y_peak) ** 2)
        return w, eta

    def _calibrate(self) -> None:
        """Place every component's design point on the printed operating point (map scaling)."""
        c, g = self.cfg, self.gas
        d, R = c.design, g.r
        self.design_x = np.array([d.rpm, d.p2_hpa, d.t2_degc, d.p3_hpa, d.t3_degc,
                                  d.p4_hpa, d.t4_degc])
        p2, p3, p4 = d.p2_hpa * _HPA, d.p3_hpa * _HPA, d.p4_hpa * _HPA
        t2, t3, t4 = d.t2_degc + _K0, d.t3_degc + _K0, d.t4_degc + _K0
        mf = d.fuel_gps * 1e-3
        if not p2 > self.p1:
            raise self._err("design.p2_hpa", "compressor exit pressure must exceed inlet")
        if not p4 > self.p_amb:
            raise self._err("design.p4_hpa", "turbine exit pressure must exceed ambient")
        if not t2 > self.t1:
            raise self._err("design.t2_degc", "compressor exit temperature must exceed inlet")
        # compressor: polytropic efficiency from the printed temperatures (isentropic: report)
        pr = p2 / self.p1
        h2, s2 = g.h(t2, 0.0), g.s(t2, 0.0)
        eta_pc = R * math.log(pr) / (s2 - self._s1)
        t2s = g.t_of_s(self._s1 + R * math.log(pr), 0.0, t2)
        self.design_eta_c_isentropic = (g.h(t2s, 0.0) - self._h1) / (h2 - self._h1)
        if not 0.3 < eta_pc < 1.0:
            raise self._err("design.t2_degc", f"implies compressor efficiency {eta_pc:.3f}")
        # burner energy balance -> air flow: m h2 + eta_b mf LHV = (m + mf) h_g(T3, far)
        eta_b = c.burner.eta_design
        q = eta_b * mf * self._lhv

        def balance(m: float) -> float:
            far = mf / m
            return m * h2 + q - (m + mf) * g.h(t3, far / (1.0 + far))

        m = q / (1150.0 * (t3 - t2))
        for _ in range(60):
            dm = 1e-7 * m
            step = balance(m) * dm / (balance(m + dm) - balance(m))
            m -= step
            if abs(step) < 1e-13 * m:
                break
        far = mf / m
        if not 0.0 < far < c.gas.far_stoich:
            raise self._err("design.t3_degc", f"burner balance gives fuel-air ratio {far:.4f}")
        k = far / (1.0 + far)
        m3 = m + mf
        self.design_air_flow, self.design_far = m, far
        self._m_ref, self._inv_mref = m, 1.0 / m
        # compressor map scaling (GSP / T-MATS style: PR - 1, corrected flow, efficiency)
        cc = c.compressor
        w_map, eta_map = self._comp_map(1.0, cc.y_design)
        self.s_pr = (pr - 1.0) / (cc.y_design * (cc.surge_pr - 1.0))
        self.s_w = (m / self._w_to_m) / w_map
        self.s_eta_c = eta_pc / eta_map
        self._dprs1 = self.s_pr * (cc.surge_pr - 1.0)
        self._ws1, self._wch1 = self.s_w * cc.surge_flow, self.s_w * cc.choke_flow
        self._etan1 = self.s_eta_c * cc.eta_peak
        self.design_pr, self.design_eta_c = pr, eta_pc
        # burner: pressure-loss factor and aerodynamic load at the printed point
        cw = m * math.sqrt(t2) / p2
        self._kb = (1.0 - p3 / p2) / (cw * cw)
        self._om_d = self._omega_raw(m, p2, t2)
        self._cb = (1.0 - eta_b) / eta_b
        # turbine: flow capacity and efficiency scaling
        tc = c.turbine
        er = p3 / p4
        s3, cp3 = g.s_cp(t3, k)
        self.s_flow_t = (m3 * math.sqrt(t3) / p3) / self._turb_g(math.log(er))
        self._inv_ntd = math.sqrt(t3) / d.rpm
        eta_pt = (s3 - g.s(t4, k)) / (R * math.log(er))
        if not 0.3 < eta_pt < 1.0:
            raise self._err("design.t4_degc", f"implies turbine efficiency {eta_pt:.3f}")
        t4s = g.t_of_s(s3 - R * math.log(er), k, t4)
        h3, h4 = g.h(t3, k), g.h(t4, k)
        self.design_eta_t_isentropic = (h3 - h4) / (h3 - g.h(t4s, k))
        self._inv_nud = math.sqrt(t3 * -math.expm1(-R / cp3 * math.log(er))) / d.rpm
        self.s_eta_t = eta_pt / (tc.eta_peak * (1.0 - tc.eta_nu_curv * (1.0 - tc.nu_opt) ** 2))
        self._tetan = self.s_eta_t * tc.eta_peak
        self.design_er, self.design_eta_t = er, eta_pt
        # power balance closes at the printed point: mechanical efficiency
        pw_c, pw_t = m * (h2 - self._h1), m3 * (h3 - h4)
        self.eta_m = pw_c / pw_t
        if not 0.9 < self.eta_m <= 1.0:
            raise self._err("design", f"the power balance at [design] needs a mechanical "
                            f"efficiency of {self.eta_m:.4f} (compressor {pw_c / 1e3:.1f} kW, "
                            f"turbine {pw_t / 1e3:.1f} kW): outside (0.9, 1]; check the printed "
                            f"temperatures and gas.cp_air")
        self.design_power_c, self.design_power_t = pw_c, pw_t
        self._pw_ref = pw_c
        # nozzle: effective area from the printed flow
        cp4 = g.h_cp(t4, k)[1]
        self._area = 1.0
        self._area = m3 / self._nozzle_flow(p4, t4, cp4 / (cp4 - R))
        self.nozzle_area = self._area
        # the healthy engine's map scalars (set_health scales them)
        self._healthy = (self._ws1, self._wch1, self._etan1, self._tetan, self.s_flow_t)
        self.health = dict.fromkeys(HEALTH_PARAMS, 0.0)

    def set_health(self, etac: float = 0.0, flowc: float = 0.0, etat: float = 0.0,
                   flowt: float = 0.0) -> None:
        """Component health as fractional changes of the map scalars (GSP's and T-MATS's
        health parameters): compressor efficiency ``etac`` (the polytropic-efficiency island
        times 1 + etac), compressor flow capacity ``flowc`` (every speed line's corrected flow,
        surge and choke lines included, times 1 + flowc), turbine efficiency ``etat`` and
        flow capacity ``flowt``. 0 everywhere: the calibrated (healthy) engine; wear is
        negative. The steady states and the operating line move; the design point data do not.
        """
        for name, v in (("etac", etac), ("flowc", flowc), ("etat", etat), ("flowt", flowt)):
            if not (math.isfinite(v) and -0.5 < v < 0.5):
                raise ClmError(f"health {name} must be a finite fraction in (-0.5, 0.5), got {v}")
        ws1, wch1, etan1, tetan, sft = self._healthy
        self._ws1, self._wch1 = ws1 * (1.0 + flowc), wch1 * (1.0 + flowc)
        self._etan1 = etan1 * (1.0 + etac)
        self._tetan = tetan * (1.0 + etat)
        self.s_flow_t = sft * (1.0 + flowt)
        self.health = {"etac": etac, "flowc": flowc, "etat": etat, "flowt": flowt}

    def _omega_raw(self, m: float, p2: float, t2: float) -> float:
        """Aerodynamic load without geometry (paper Eq. 3, combustor-inlet P in kPa and T)."""
        return m / ((p2 * 1e-3) ** self._b_pexp * math.exp(t2 / self._b_tk))

    # -- components (hot path: plain floats) ----------------------------------------------------

    def _turb_g(self, ler: float) -> float:
        """Normalised turbine flow function of ln(ER): 1 when choked, odd in ln(ER)."""
        lx = self._t_a * ler
        if lx >= self._t_lxc:
            return 1.0
        if lx > self._lin:
            return _nozzle_psi(lx, self._t_gk) / self._t_psimax
        return self._t_glin * lx / self._lin

    def _nozzle_flow(self, p4: float, t4: float, gam: float) -> float:
        lpr = math.log(p4 / self.p_amb)
        lcrit = gam / (gam - 1.0) * math.log((gam + 1.0) / 2.0)
        base = self._area * p4 / math.sqrt(self.gas.r * t4)
        if lpr >= lcrit:
            return base * _nozzle_psi(lcrit, gam)
        if lpr > self._lin:
            return base * _nozzle_psi(lpr, gam)
        return base * _nozzle_psi(self._lin, gam) * lpr / self._lin

    def _thrust(self, m: float, p4: float, t4: float, gam: float, cp4: float) -> float:
        """Gross thrust = net thrust at SLS: m V_jet + (p_exit - p_amb) A when choked."""
        lpr = math.log(p4 / self.p_amb)
        if lpr <= 0.0 or m <= 0.0:
            return 0.0
        lcrit = gam / (gam - 1.0) * math.log((gam + 1.0) / 2.0)
        if lpr >= lcrit:
            v = self._cv * math.sqrt(2.0 * cp4 * t4 * (gam - 1.0) / (gam + 1.0))
            return m * v + (p4 * math.exp(-lcrit) - self.p_amb) * self._area
        v = self._cv * math.sqrt(-2.0 * cp4 * t4 * math.expm1(-(gam - 1.0) / gam * lpr))
        return m * v

    def _speed(self, rpm: float) -> Tup:
        """Speed-dependent compressor quantities (once per rotor speed)."""
        n = rpm * self._n_per_rpm
        if n < self._nmin:  # start-up region not modelled: maps frozen, power ~ N^2
            n = self._nmin
            r_min = self._nmin / self._n_per_rpm
            rpm, fac = r_min, max(rpm, 0.0) / (r_min * r_min)
        else:
            fac = 1.0 / rpm
        dprs = self._dprs1 * n ** self._c_pe
        ws = self._ws1 * n ** self._c_se
        wch = self._wch1 * n ** self._c_ce
        dw = max(0.02 * wch, wch - ws)
        e, yl = self._eps, self._ylin
        sq = math.sqrt(1.0 - yl * yl)
        wlin = ws + dw * ((1.0 - e) * sq + e * (1.0 - yl))
        slin = -dw * ((1.0 - e) * yl / sq + e)
        etan = self._etan1 * (1.0 - self._c_ncurv * (n - self._c_npk) ** 2)
        return (rpm, n, dprs, ws, dw, wlin, slin, etan, fac)

    def _compressor(self, sp: Tup, p2: float, tg: float) -> Tup:
        """(m, PR, y, eta_p, T2, h2) at exit pressure p2; tg: guess of T2 (0: none)."""
        _, _, dprs, ws, dw, wlin, slin, etan, _ = sp
        pr = p2 * self._inv_p1
        y = (pr - 1.0) / dprs
        e = self._eps
        if y < 0.0:
            w = ws + dw - e * dw * y
        elif y <= self._ylin:
            w = ws + dw * ((1.0 - e) * math.sqrt(1.0 - y * y) + e * (1.0 - y))
        else:
            w = wlin + slin * (y - self._ylin)
        eta = etan * (1.0 - self._c_ycurv * (y - self._c_ypk) ** 2)
        eta = max(eta, self._c_etamin)
        g = self.gas
        ds = g.r * math.log(pr) / eta  # polytropic compression: ds = R ln(PR) / eta_p
        t2 = g.t_of_s(self._s1 + ds, 0.0, tg if tg > 0.0 else self.t1 * math.exp(ds / 1005.0))
        return (w * self._w_to_m, pr, y, eta, t2, g.h_cp(t2, 0.0)[0])

    def _burner_eta(self, m: float, p2: float, t2: float) -> float:
        """Burner efficiency from the aerodynamic load (simplified paper Eq. 3-4)."""
        if m <= 0.0:
            return 1.0
        om = self._omega_raw(m, p2, t2) / self._om_d
        return 1.0 / (1.0 + self._cb * om ** self._b_eexp)

    def _front(self, sp: Tup, mf: float, p2: float, prev: Tup | None) -> Tup:
        """Compressor + burner at speed, fuel (kg/s) and P2, volumes V2 and V3 quasi-steady."""
        m, pr, y, eta, t2, h2 = self._compressor(sp, p2, prev[4] if prev else 0.0)
        cw = m * math.sqrt(t2) / p2
        loss = self._kb * cw * cw
        p3 = p2 * (1.0 - loss) if loss < 0.9 else 0.1 * p2
        eta_b = self._burner_eta(m, p2, t2)
        mb = max(0.001 * self._m_ref, m)
        far = mf / mb
        burned = mf if far <= self._far_st else self._far_st * mb
        k = far / (1.0 + far)
        h3 = (mb * h2 + eta_b * self._lhv * burned) / (mb + mf)
        t3 = self.gas.t_of_h(h3, k, prev[10] if prev else t2 + (h3 - h2) / 1150.0)
        s3, cp3 = self.gas.s_cp(t3, k)
        return (m, pr, y, eta, t2, h2, p3, eta_b, far, k, t3, h3, s3, cp3, sp[3], sp[2])

    def _turbine(self, rpm: float, p3: float, t3: float, s3: float, cp3: float, k: float,
                 p4: float, tg: float) -> Tup:
        """(m_t, T4, h4, eta_p, cp4) of the turbine; tg: guess of T4 (0: none)."""
        g = self.gas
        ler = math.log(p3 / p4)
        if ler > 1e-6:  # efficiency vs blade-speed ratio nu = U / c_isentropic
            nu = rpm / math.sqrt(t3 * -math.expm1(-g.r / cp3 * ler)) * self._inv_nud
            eta = self._tetan * (1.0 - self._t_nucurv * (nu - self._t_nuopt) ** 2)
            eta = max(eta, self._t_etamin)
        else:
            eta = self._t_etamin
        ds = eta * g.r * ler  # polytropic expansion
        t4 = g.t_of_s(s3 - ds, k, tg if tg > 0.0 else t3 * math.exp(-ds / cp3))
        h4, cp4 = g.h_cp(t4, k)
        rt3 = math.sqrt(t3)
        mt = self.s_flow_t * self._turb_g(ler) \
            * (1.0 + self._t_cf * (rpm / rt3 * self._inv_ntd - 1.0)) * p3 / rt3
        return (mt, t4, h4, eta, cp4)

    def _back(self, sp: Tup, fr: Tup, p4: float, prev: Tup | None) -> Tup:
        """Turbine + nozzle for a front solution and P4 (volume V4 quasi-steady)."""
        mt, t4, h4, eta, cp4 = self._turbine(sp[0], fr[6], fr[10], fr[12], fr[13], fr[9], p4,
                                             prev[1] if prev else 0.0)
        gam = cp4 / (cp4 - self.gas.r)
        return (mt, t4, h4, self._nozzle_flow(p4, t4, gam), eta, gam, cp4)

    def _ndot(self, sp: Tup, fr: Tup, bk: Tup) -> float:
        """Rotor acceleration (rpm/s), paper Eq. 8: eta_m P_t - P_c = (2 pi/60)^2 I N dN/dt."""
        return (self.eta_m * bk[0] * (fr[11] - bk[2]) - fr[0] * (fr[5] - self._h1)) \
            * self._inv_ki * sp[8]

    # -- quasi-steady gas path -------------------------------------------------------------------

    def _resid(self, sp: Tup, mf: float, p2: float, p4: float, pf: Tup | None,
               pb: Tup | None) -> tuple[float, float, Tup, Tup]:
        """Mass balances of V3 and V4 (V2's and the energy balances hold by construction)."""
        fr = self._front(sp, mf, p2, pf)
        bk = self._back(sp, fr, p4, pb)
        return (bk[0] - fr[0] - mf) * self._inv_mref, (bk[3] - bk[0]) * self._inv_mref, fr, bk

    def _jac(self, sp: Tup, mf: float, p2: float, p4: float, r1: float, r2: float, fr: Tup,
             bk: Tup) -> Tup:
        """Forward-difference Jacobian of the residual (P4 changes only the back end)."""
        h2, h4 = self._fd * p2, self._fd * p4
        a1, a2, _, _ = self._resid(sp, mf, p2 + h2, p4, fr, bk)
        bk4 = self._back(sp, fr, p4 + h4, bk)
        b1 = (bk4[0] - fr[0] - mf) * self._inv_mref
        b2 = (bk4[3] - bk4[0]) * self._inv_mref
        return ((a1 - r1) / h2, (b1 - r1) / h4, (a2 - r2) / h2, (b2 - r2) / h4)

    def _solve(self, sp: Tup, mf: float, p2: float, p4: float, jac: Tup | None,
               pf: Tup | None, pb: Tup | None, max_iter: int) -> tuple:
        """Chord/Newton on (P2, P4) in Pa from a warm start, Jacobian refreshed when progress
        is slow, backtracking on a fresh one. Returns (p2, p4, front, back, jac, r1, r2,
        iterations); front is None when it did not converge."""
        tol = self._tol
        p2min, p4min = 0.3 * self.p1, 0.5 * self.p_amb
        try:
            r1, r2, fr, bk = self._resid(sp, mf, p2, p4, pf, pb)
            it, fresh = 0, False
            while not (-tol < r1 < tol and -tol < r2 < tol):
                if it >= max_iter:
                    break
                it += 1
                if jac is None:
                    jac = self._jac(sp, mf, p2, p4, r1, r2, fr, bk)
                    fresh = True
                j11, j12, j21, j22 = jac
                det = j11 * j22 - j12 * j21
                d2 = (-r1 * j22 + j12 * r2) / det
                d4 = (-j11 * r2 + j21 * r1) / det
                sc = max(abs(d2) / (0.2 * p2), abs(d4) / (0.2 * p4), 1.0)
                d2, d4 = d2 / sc, d4 / sc
                n0 = max(abs(r1), abs(r2))
                lam = 1.0
                while True:
                    q2, q4 = max(p2 + lam * d2, p2min), max(p4 + lam * d4, p4min)
                    try:
                        s1, s2, fs, bs = self._resid(sp, mf, q2, q4, fr, bk)
                        nn = max(abs(s1), abs(s2))
                    except _NUMERIC:
                        nn = math.inf
                    if nn < (0.5 if not fresh else 1.0) * n0 or nn < tol:
                        break  # accepted
                    if not fresh:
                        jac = None  # stale Jacobian: refresh at the current point and retry
                        break
                    lam *= 0.5
                    if lam < 1e-3:
                        return p2, p4, None, None, jac, r1, r2, it
                if jac is None:
                    continue
                # Broyden rank-1 update of the Jacobian along the accepted step (no evaluations)
                e2, e4 = q2 - p2, q4 - p4
                den = e2 * e2 + e4 * e4
                if den > 1e-18 * (p2 * p2 + p4 * p4):
                    u1 = (s1 - r1 - j11 * e2 - j12 * e4) / den
                    u2 = (s2 - r2 - j21 * e2 - j22 * e4) / den
                    jac = (j11 + u1 * e2, j12 + u1 * e4, j21 + u2 * e2, j22 + u2 * e4)
                p2, p4, r1, r2, fr, bk, fresh = q2, q4, s1, s2, fs, bs, False
            else:
                # a physical gas path: flows forward, P3 > P4 > ambient (the map extensions
                # beyond surge and choke admit spurious roots)
                if fr[0] > 0.0 and bk[0] > 0.0 and fr[6] > p4 > self.p_amb:
                    return p2, p4, fr, bk, jac, r1, r2, it
        except _NUMERIC:
            pass
        return p2, p4, None, None, jac, math.nan, math.nan, max_iter

    def _solve_robust(self, sp: Tup, mf: float, p2: float, p4: float, jac: Tup | None,
                      pf: Tup | None, pb: Tup | None) -> tuple:
        """:meth:`_solve` from the warm start; on failure again from the operating line."""
        res = self._solve(sp, mf, p2, p4, jac, pf, pb, self._max_iter)
        if res[2] is not None:
            return res
        g2, g4 = self._guess(sp[0])
        res2 = self._solve(sp, mf, g2 * _HPA, g4 * _HPA, None, None, None, 3 * self._max_iter)
        return res2[:7] + (res[7] + res2[7],)

    # -- outputs -------------------------------------------------------------------------------

    def _surge_margin(self, fr: Tup) -> float:
        """K_p = (W/PR)_op / (W/PR)_surge at the same corrected speed (paper Eq. 1)."""
        return (fr[0] / self._w_to_m / fr[1]) / (fr[14] / (1.0 + fr[15]))

    def _outputs(self, rpm: float, sp: Tup, fr: Tup, bk: Tup, p4: float, converged: bool,
                 iterations: int, rpm_peak: float = 0.0) -> ClmOutputs:
        x = np.array([rpm, fr[1] * self.p1 / _HPA, fr[4] - _K0, fr[6] / _HPA, fr[10] - _K0,
                      p4 / _HPA, bk[1] - _K0])
        km = self._surge_margin(fr)
        far, eta_b = fr[8], fr[7]
        return ClmOutputs(x=x, surge_margin=km, thrust_N=self._thrust(bk[3], p4, bk[1], bk[5],
                                                                       bk[6]),
                          air_flow=fr[0], converged=converged, iterations=iterations,
                          surge=km <= 1.0, flameout=self._flameout(far, eta_b),
                          overspeed=max(rpm, rpm_peak) > self.rpm_max, fuel_air_ratio=far,
                          burner_efficiency=eta_b, rpm_rate=self._ndot(sp, fr, bk))

    def _flameout(self, far: float, eta_b: float) -> bool:
        return far < self._lean or far > self._rich or eta_b < self._eta_fo

    @staticmethod
    def _inputs(rpm: float, fuel: float) -> tuple[float, float]:
        rpm, fuel = float(rpm), float(fuel)
        if not (math.isfinite(rpm) and math.isfinite(fuel)):
            raise ClmError(f"non-finite input: rpm {rpm}, fuel {fuel}")
        return max(rpm, 0.0), max(fuel, 0.0) * 1e-3

    # -- public API: quasi-steady evaluation and time step ---------------------------------------

    def state_at(self, rpm: float) -> ClmState:
        """A state at ``rpm`` with the gas-path warm start taken from the operating line."""
        p2, p4 = self._guess(float(rpm))
        return ClmState(float(rpm), p2, p4)

    def gas_path(self, state: ClmState, fuel: float) -> tuple[ClmState, ClmOutputs]:
        """Quasi-steady gas path at the state's speed and ``fuel`` (the rotor need not be in
        equilibrium: ``rpm_rate`` of the outputs is its acceleration). Like :meth:`step` with
        dt = 0; never raises for finite inputs."""
        return self.step(state, fuel, 0.0)

    def step(self, state: ClmState, fuel: float, dt: float) -> tuple[ClmState, ClmOutputs]:
        """Advance the rotor by dt (s) at constant fuel (g/s); the gas path is quasi-steady.

        Classic RK4 on dN/dt = (eta_m P_t - P_c) / ((2 pi/60)^2 I N), the gas path solved at
        every stage (warm start: the first stage's solution plus its sensitivity to speed
        times the stage's speed change), sub-steps of at most ``solver.max_substep_s``; the
        returned outputs are those of the gas path at the new speed with this fuel.

        Pure (``state`` is not changed). Never raises for finite inputs: a gas path that does
        not converge holds the speed and the input state's gas path and reports
        ``converged=False``; speed is clamped to >= 0, negative fuel is taken as 0, dt <= 0
        evaluates without advancing, a settled rotor (speed change per sub-step below 1e-9)
        ends the integration early, and at most 50 000 sub-steps (1000 s) are integrated.
        Non-finite inputs raise :class:`ClmError`.
        """
        rpm0, mf = self._inputs(state.rpm, fuel)
        dt = float(dt)
        if not math.isfinite(dt):
            raise ClmError(f"non-finite dt {dt}")
        p2, p4 = state.p2 * _HPA, state.p4 * _HPA
        if not (math.isfinite(p2) and math.isfinite(p4) and p2 > 0.0 and p4 > 0.0):
            g2, g4 = self._guess(rpm0)
            p2, p4 = g2 * _HPA, g4 * _HPA
        nsub = min(math.ceil(dt / self._max_h), _MAX_SUBSTEPS) if dt > 0.0 else 0
        h = min(dt / nsub, self._max_h) if nsub else 0.0
        rpm, total = rpm0, 0
        jac = fr = bk = None
        for i in range(nsub + 1):
            sp = self._speed(rpm)
            p2, p4, fr, bk, jac, r1, r2, it = self._solve_robust(sp, mf, p2, p4, jac, fr, bk)
            total += it
            if fr is None:
                return self._fallback(state, rpm0, mf, total)
            if i == nsub:
                break
            k1 = self._ndot(sp, fr, bk)
            if abs(k1) * h < 1e-9 * max(rpm, 1.0):
                break  # settled: the remaining sub-steps change nothing (final point = this)
            try:  # sensitivity of the gas path to speed: predictor for the stages
                if jac is None or it > 0:  # Jacobian at this solution: chord for the stages
                    jac = self._jac(sp, mf, p2, p4, r1, r2, fr, bk)
                dn = 1e-5 * max(rpm, 1000.0)
                a1, a2, _f, _b = self._resid(self._speed(rpm + dn), mf, p2, p4, fr, bk)
                j11, j12, j21, j22 = jac
                det = j11 * j22 - j12 * j21
                e1, e2 = (a1 - r1) / dn, (a2 - r2) / dn
                dp2 = (-e1 * j22 + j12 * e2) / det
                dp4 = (-j11 * e2 + j21 * e1) / det
            except _NUMERIC:
                dp2 = dp4 = 0.0
            # stages: warm start p(N) = p + p'(N - N0) + c (N - N0)^2, c from the last stage
            ks = [k1]
            f_s, b_s = fr, bk
            c2 = c4 = 0.0
            for c in (0.5, 0.5, 1.0):
                r = max(rpm + c * h * ks[-1], 0.0)
                sp_s = self._speed(r)
                dn = r - rpm
                res = self._solve_robust(sp_s, mf, p2 + (dp2 + c2 * dn) * dn,
                                         p4 + (dp4 + c4 * dn) * dn, jac, f_s, b_s)
                total += res[7]
                if res[2] is None:
                    return self._fallback(state, rpm0, mf, total)
                f_s, b_s = res[2], res[3]
                if dn * dn > 1e-6:
                    c2 = (res[0] - p2 - dp2 * dn) / (dn * dn)
                    c4 = (res[1] - p4 - dp4 * dn) / (dn * dn)
                ks.append(self._ndot(sp_s, f_s, b_s))
            rpm_new = max(rpm + h / 6.0 * (ks[0] + 2.0 * ks[1] + 2.0 * ks[2] + ks[3]), 0.0)
            dn = rpm_new - rpm
            p2, p4 = p2 + (dp2 + c2 * dn) * dn, p4 + (dp4 + c4 * dn) * dn
            rpm = rpm_new
        new = ClmState(rpm, p2 / _HPA, p4 / _HPA)
        return new, self._outputs(rpm, sp, fr, bk, p4, True, total,  # type: ignore[arg-type]
                                  rpm_peak=rpm0)

    def _fallback(self, state: ClmState, rpm: float, mf: float,
                  iterations: int) -> tuple[ClmState, ClmOutputs]:
        """Non-converged step: speed held, the input state's gas path, flags from there."""
        p2, p4 = state.p2 * _HPA, state.p4 * _HPA
        if not (math.isfinite(p2) and math.isfinite(p4) and p2 > 0.0 and p4 > 0.0):
            g2, g4 = self._guess(rpm)
            p2, p4 = g2 * _HPA, g4 * _HPA
        sp = self._speed(rpm)
        try:
            fr = self._front(sp, mf, p2, None)
            bk = self._back(sp, fr, p4, None)
            out = self._outputs(rpm, sp, fr, bk, p4, False, iterations)
            out.rpm_rate = 0.0
            if not all(math.isfinite(v) for v in (*out.x, out.surge_margin, out.thrust_N,
                                                  out.air_flow)):
                raise ValueError("non-finite")
        except _NUMERIC:
            far = mf / self._m_ref
            out = ClmOutputs(x=self.design_x.copy(), surge_margin=1.0, thrust_N=0.0,
                             air_flow=self._m_ref, converged=False, iterations=iterations,
                             surge=True, flameout=self._flameout(far, 1.0),
                             overspeed=rpm > self.rpm_max,
                             fuel_air_ratio=far)
            out.x[0] = rpm
        return ClmState(rpm, p2 / _HPA, p4 / _HPA), out

    # -- steady states ---------------------------------------------------------------------------

    def _trim_resid(self, rpm: float, mf: float, p2: float, p4: float) -> np.ndarray:
        sp = self._speed(rpm)
        r1, r2, fr, bk = self._resid(sp, mf, p2, p4, None, None)
        pw = self.eta_m * bk[0] * (fr[11] - bk[2]) - fr[0] * (fr[5] - self._h1)
        return np.array([r1, r2, pw / self._pw_ref])

    def _newton3(self, fun: Callable[[np.ndarray], np.ndarray],
                 v: np.ndarray) -> np.ndarray | None:
        """Damped Newton on 3 normalised unknowns (trims; not the hot path)."""
        try:
            r = fun(v)
            for _ in range(80):
                n0 = float(np.max(np.abs(r)))
                if n0 < self._tol:
                    return v
                jac = np.empty((3, 3))
                for j in range(3):
                    dv = np.zeros(3)
                    dv[j] = 1e-7 * max(abs(v[j]), 1e-3)
                    jac[:, j] = (fun(v + dv) - r) / dv[j]
                d = np.linalg.solve(jac, -r)
                d /= max(1.0, float(np.max(np.abs(d) / (0.15 * np.maximum(np.abs(v), 1e-3)))))
                lam = 1.0
                while lam > 1e-3:
                    try:
                        rn = fun(v + lam * d)
                        if np.all(np.isfinite(rn)) and float(np.max(np.abs(rn))) < n0:
                            break
                    except _NUMERIC:
                        pass
                    lam *= 0.5
                else:
                    return None
                v, r = v + lam * d, rn
        except (*_NUMERIC, np.linalg.LinAlgError):
            return None
        return None

    def _trim_at(self, rpm: float, guess: Tup) -> Tup | None:
        """(p2 hPa, p4 hPa, fuel g/s) in equilibrium at rpm from a guess, or None."""
        d = self.cfg.design
        sc = np.array([d.p2_hpa, d.p4_hpa, d.fuel_gps])

        def fun(v: np.ndarray) -> np.ndarray:
            p = v * sc
            return self._trim_resid(rpm, p[2] * 1e-3, p[0] * _HPA, p[1] * _HPA)

        v = self._newton3(fun, np.asarray(guess, dtype=float) / sc)
        if v is None or not self._physical_steady(rpm, *(v * sc)):
            return None
        return tuple(float(x) for x in v * sc)

    def _physical_steady(self, rpm: float, p2: float, p4: float, fuel: float) -> bool:
        """A steady state exists only with a lit burner and left of the surge line (surge is
        not a steady state; the map extensions beyond it would admit one)."""
        if not (fuel > 0.0 and rpm > 0.0):
            return False
        sp = self._speed(rpm)
        fr = self._front(sp, fuel * 1e-3, p2 * _HPA, None)
        bk = self._back(sp, fr, p4 * _HPA, None)
        return (self._surge_margin(fr) > 1.0 and not self._flameout(fr[8], fr[7])
                and fr[0] > 0.0 and fr[6] > p4 * _HPA > self.p_amb and bk[0] > 0.0)

    def _build_operating_line(self) -> None:
        """Steady operating line on a speed grid: warm starts for trims and cold starts."""
        d = self.cfg.design
        start = self._trim_at(d.rpm, (d.p2_hpa, d.p4_hpa, d.fuel_gps))
        if start is None:
            raise self._err("design", "no steady state at the design speed")
        line = {d.rpm: start}
        for sign in (-1.0, 1.0):
            prev, r = start, d.rpm
            while True:
                r += sign * 0.02 * d.rpm
                if not max(0.1, self._nmin) * d.rpm <= r <= 1.35 * d.rpm:
                    break
                sol = self._trim_at(r, prev)
                if sol is None:
                    break
                line[r] = prev = sol
        keys = sorted(line)
        self.line_rpm = np.array(keys)
        self.line = np.array([line[k] for k in keys])  # columns: p2 hPa, p4 hPa, fuel g/s

    def _guess(self, rpm: float) -> tuple[float, float]:
        """Gas-path warm start (p2, p4 in hPa) from the operating line."""
        return (float(np.interp(rpm, self.line_rpm, self.line[:, 0])),
                float(np.interp(rpm, self.line_rpm, self.line[:, 1])))

    def _steady(self, rpm: float, fuel: float, p2: float, p4: float) -> tuple[ClmState,
                                                                              ClmOutputs]:
        sp = self._speed(rpm)
        res = self._solve(sp, fuel * 1e-3, p2 * _HPA, p4 * _HPA, None, None, None,
                          self._max_iter)
        if res[2] is None:
            raise ClmError(f"steady state at {rpm:.0f} rpm, {fuel:.2f} g/s: gas path failed")
        q2, q4, fr, bk = res[:4]
        return ClmState(rpm, q2 / _HPA, q4 / _HPA), self._outputs(rpm, sp, fr, bk, q4, True,
                                                                   res[7])

    def trim(self, rpm: float) -> tuple[ClmState, float, ClmOutputs]:
        """Steady state at the given speed: (state, fuel g/s, outputs); ClmError if unreachable."""
        rpm = float(rpm)
        if not (math.isfinite(rpm) and rpm > 0.0):
            raise ClmError(f"trim: speed must be positive and finite, got {rpm}")
        lr = self.line_rpm
        guess = tuple(float(np.interp(rpm, lr, self.line[:, j])) for j in range(3))
        sol = self._trim_at(rpm, guess)
        if sol is None:
            sol = self._trim_at(rpm, tuple(self.line[int(np.argmin(np.abs(lr - rpm)))]))
        if sol is None:
            raise ClmError(f"trim: no steady state at {rpm:.0f} rpm (none found, or it would be "
                           f"beyond the surge line or outside the burner limits; the operating "
                           f"line exists for {lr[0]:.0f}-{lr[-1]:.0f} rpm)")
        st, out = self._steady(rpm, sol[2], sol[0], sol[1])
        return st, sol[2], out

    def trim_fuel(self, fuel: float) -> tuple[ClmState, ClmOutputs]:
        """Steady state for a given fuel flow (g/s); ClmError if unreachable."""
        fuel = float(fuel)
        if not (math.isfinite(fuel) and fuel > 0.0):
            raise ClmError(f"trim_fuel: fuel must be positive and finite, got {fuel}")
        lf = self.line[:, 2]
        order = np.argsort(lf)
        r0 = float(np.interp(fuel, lf[order], self.line_rpm[order]))
        p20, p40 = self._guess(r0)
        d = self.cfg.design
        sc = np.array([d.p2_hpa, d.p4_hpa, d.rpm])

        def fun(v: np.ndarray) -> np.ndarray:
            p = v * sc
            return self._trim_resid(p[2], fuel * 1e-3, p[0] * _HPA, p[1] * _HPA)

        v = self._newton3(fun, np.array([p20, p40, r0]) / sc)
        p = v * sc if v is not None else None
        if p is None or not self._physical_steady(float(p[2]), float(p[0]), float(p[1]), fuel):
            raise ClmError(f"trim_fuel: no steady state for {fuel:.2f} g/s (none found, or "
                           f"it would be beyond the surge line or outside the burner limits)")
        return self._steady(float(p[2]), fuel, float(p[0]), float(p[1]))

    # -- full 7-state ODE --------------------------------------------------------------------------

    def flows(self, x7: np.ndarray, fuel: float) -> dict[str, float]:
        """Everything behind :meth:`derivatives`: component flows (kg/s), powers (W),
        efficiencies, the energy flows of each volume (W) and the 7 derivatives."""
        g = self.gas
        R = g.r
        rpm = float(x7[0])
        p2, t2 = float(x7[1]) * _HPA, float(x7[2]) + _K0
        p3, t3 = float(x7[3]) * _HPA, float(x7[4]) + _K0
        p4, t4 = float(x7[5]) * _HPA, float(x7[6]) + _K0
        mf = max(float(fuel), 0.0) * 1e-3
        sp = self._speed(rpm)
        mc, pr, _, eta_c, t2c, h2c = self._compressor(sp, p2, 0.0)
        # burner flow from its loss law (P2 - P3)/P2 = kb (m sqrt(T2)/P2)^2
        dp = (p2 - p3) / p2
        mb = math.copysign(p2 / math.sqrt(t2) * math.sqrt(abs(dp) / self._kb), dp)
        eta_b = self._burner_eta(mb, p2, t2)
        mbp = max(0.001 * self._m_ref, mb)
        far = mf / mbp
        burned = mf if far <= self._far_st else self._far_st * mbp
        k = far / (1.0 + far)
        q = eta_b * self._lhv * burned
        h3, cp3 = g.h_cp(t3, k)
        s3 = g.s(t3, k)
        mt, t4t, h4t, eta_t, _ = self._turbine(sp[0], p3, t3, s3, cp3, k, p4, 0.0)
        h4, cp4 = g.h_cp(t4, k)
        gam = cp4 / (cp4 - R)
        mn = self._nozzle_flow(p4, t4, gam)
        h2, cp2 = g.h_cp(t2, 0.0)
        v = self.cfg.volumes
        # V2: compressor delivery in, burner flow out (air)
        e2_in, e2_out = mc * h2c, mb * h2
        m2 = p2 * v.v2 / (R * t2)
        dm2 = mc - mb
        dt2 = (e2_in - e2_out - (h2 - R * t2) * dm2) / (m2 * (cp2 - R))
        # V3: air at h(T2) plus the fuel's heat release in, turbine flow (products) out
        e3_in, e3_out = mb * h2 + q, mt * h3
        m3 = p3 * v.v3 / (R * t3)
        dm3 = mb + mf - mt
        dt3 = (e3_in - e3_out - (h3 - R * t3) * dm3) / (m3 * (cp3 - R))
        # V4: turbine exit flow in, nozzle flow out
        e4_in, e4_out = mt * h4t, mn * h4
        m4 = p4 * v.v4 / (R * t4)
        dm4 = mt - mn
        dt4 = (e4_in - e4_out - (h4 - R * t4) * dm4) / (m4 * (cp4 - R))
        pw_c, pw_t = mc * (h2c - self._h1), mt * (h3 - h4t)
        return dict(  # noqa: C408 -- thirty named diagnostics read best as keywords
            dN=(self.eta_m * pw_t - pw_c) * self._inv_ki * sp[8],
            dP2=R / v.v2 * (t2 * dm2 + m2 * dt2) / _HPA, dT2=dt2,
            dP3=R / v.v3 * (t3 * dm3 + m3 * dt3) / _HPA, dT3=dt3,
            dP4=R / v.v4 * (t4 * dm4 + m4 * dt4) / _HPA, dT4=dt4,
            m_c=mc, m_b=mb, m_f=mf, m_t=mt, m_n=mn, q_burner=q, far=far, eta_b=eta_b,
            eta_c=eta_c, eta_t=eta_t, pr=pr, t2_delivery=t2c - _K0, t4_turbine=t4t - _K0,
            power_c=pw_c, power_t=pw_t, e2_in=e2_in, e2_out=e2_out, e3_in=e3_in,
            e3_out=e3_out, e4_in=e4_in, e4_out=e4_out, gamma4=gam, cp4=cp4,
            surge_margin=(mc / self._w_to_m / pr) / (sp[3] / (1.0 + sp[2])))

    def derivatives(self, x7: np.ndarray, fuel: float) -> np.ndarray:
        """Full 7-state right-hand side f(x, u) (paper Eq. 8-10) in engine.toml units per
        second: [rpm/s, hPa/s, K/s, hPa/s, K/s, hPa/s, K/s]; fuel in g/s."""
        f = self.flows(x7, fuel)
        return np.array([f["dN"], f["dP2"], f["dT2"], f["dP3"], f["dT3"], f["dP4"], f["dT4"]])

    def outputs_of(self, x7: np.ndarray, fuel: float) -> ClmOutputs:
        """Outputs (surge margin, thrust, air flow, flags) of a full 7-state x and fuel."""
        f = self.flows(x7, fuel)
        x = np.asarray(x7, dtype=float).copy()
        km = f["surge_margin"]
        thrust = self._thrust(f["m_n"], x[5] * _HPA, x[6] + _K0, f["gamma4"], f["cp4"])
        return ClmOutputs(x=x, surge_margin=km, thrust_N=thrust, air_flow=f["m_c"],
                          converged=True, iterations=0, surge=km <= 1.0,
                          flameout=self._flameout(f["far"], f["eta_b"]),
                          overspeed=x[0] > self.rpm_max, fuel_air_ratio=f["far"],
                          burner_efficiency=f["eta_b"], rpm_rate=f["dN"])

    def linearize(self, rpm: float, *, rel_step: float = 1e-6) -> LinearPoint:
        """Central-difference Jacobians of :meth:`derivatives` at the steady state of ``rpm``.

        Steps: rel_step times the speed, the pressures, the absolute temperatures (K) and the
        fuel. C selects RPM, P2, T2, P4, T4 (states 1, 2, 3, 6, 7); D = 0: the outputs are
        states, the CLM has no feed-through."""
        _, u0, out = self.trim(rpm)
        x0 = out.x.copy()
        scale = x0 + np.array([0.0, 0.0, _K0, 0.0, _K0, 0.0, _K0])
        a = np.empty((7, 7))
        for j in range(7):
            hj = rel_step * scale[j]
            xp, xm = x0.copy(), x0.copy()
            xp[j] += hj
            xm[j] -= hj
            a[:, j] = (self.derivatives(xp, u0) - self.derivatives(xm, u0)) / (2.0 * hj)
        hu = rel_step * u0
        b = (self.derivatives(x0, u0 + hu) - self.derivatives(x0, u0 - hu)) / (2.0 * hu)
        c = np.zeros((5, 7))
        for i, j in enumerate(OUTPUT_STATES):
            c[i, j] = 1.0
        return LinearPoint(A=a, B=b, C=c, D=np.zeros(5), x0=x0, u0=u0,
                           surge_margin=out.surge_margin, thrust_N=out.thrust_N)
