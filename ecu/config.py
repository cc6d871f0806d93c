"""Configuration of the ECU core (pydantic): controller choice, gains, FD tuning, thresholds.

Every field has the default the shipped scenarios were validated with; docs/fd.md and docs/ftc.md
say how each was chosen. The process-level settings (bus, mode, realtime) live in
:mod:`ecu.settings` and embed this model.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

__all__ = [
    "ActuatorFDConfig",
    "DynamicsConfig",
    "EcuConfig",
    "FlameoutConfig",
    "GLRConfig",
    "HealthConfig",
    "PAMConfig",
    "PIConfig",
    "PlausibilityConfig",
    "ProtectionConfig",
    "SMCConfig",
    "SupervisorConfig",
]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


#: the paper's PI gains (Sec. 4.1, converted from kg/s to g/s: x 1000) and the SMC reaching rate
#: of the shipped design (docs/ftc.md "Design values")
PAPER_PI_KP, PAPER_PI_KI, DEFAULT_SMC_PHI = 8.0e-3, 2.0e-2, -45.0


class PIConfig(_Strict):
    """PI baseline gains. None (both): the envelope folder's tuned pair (``design.toml``,
    docs/ftc.md "The physical rotor") if it has one, else the paper's (Sec. 4.1); one given
    and the other None: the other is the paper's."""

    kp: float | None = Field(default=None, ge=0.0, description="g/s per rpm (None: above)")
    ki: float | None = Field(default=None, ge=0.0, description="g/s per rpm s (None: above)")


class ActuatorFDConfig(_Strict):
    """Modified KF on [x; beta] (paper Eq. 20-27)."""

    lam: float = Field(default=0.9, gt=0.0, le=1.0, description="forgetting factor lambda")
    q_beta: float = Field(default=2.5e-3, gt=0.0, description="random-walk std of beta per tick")
    q_state_scale: float = Field(default=1.0, gt=0.0, description="scales Q_x from the noise")
    window: int = Field(default=5, ge=1, le=100, description="L of Eq. 27")
    alpha: float | None = Field(default=1e-9, gt=0.0, lt=1.0)
    threshold: float | None = Field(default=None, gt=0.0, description="l_beta set directly")


class GLRConfig(_Strict):
    """Robust KF (Eq. 41-47) with the GLR of Eq. 49-56."""

    window: int = Field(default=5, ge=1, le=100, description="L of Eq. 48-51")
    alpha: float | None = Field(default=1e-9, gt=0.0, lt=1.0)
    threshold: float | None = Field(default=None, gt=0.0)
    scale_floor: float = Field(default=1.0, gt=0.0, description="lower bound of S_k (Eq. 44)")
    refine: bool | None = Field(default=None, description="keep refining an accepted estimate "
                                "(ecu/fd/glr.py; None: in envelope mode only)")
    compensate_actuator_filter: bool | None = Field(
        default=None, description="an accepted estimate corrects the actuator filter's state "
        "too, by its own Willsky-Jones signature (ecu/fd/actuator.py bias_signature; None: in "
        "envelope mode only)")
    health_uncertainty: float = Field(
        default=0.02, ge=0.0, le=0.2, description="std of the learned component health in the "
        "directions steady running cannot tell apart (fraction): the robust KF's innovation "
        "covariance includes what it makes of the outputs off the operating line (ecu/core.py "
        "_health_cov; 0: the model trusted exactly; no effect without health)")


class PAMConfig(_Strict):
    """Pseudo-actuator model with modified KF (Eq. 58-63)."""

    a_f: float = Field(default=0.45, gt=0.0, lt=1.0, description="A_f = a_f I")
    lam: float = Field(default=0.9, gt=0.0, le=1.0)
    q_tau: float = Field(default=2.5e-3, gt=0.0, description="random-walk std of tau, x nominal")
    window: int | None = Field(default=None, ge=1, le=100,
                               description="L of Eq. 63 (None: 5 as the paper; envelope: 10)")
    alpha: float | None = Field(default=1e-9, gt=0.0, lt=1.0)
    threshold: float | None = Field(default=None, gt=0.0)


class SupervisorConfig(_Strict):
    """Decision logic on the statistics (docs/fd.md, 'Supervisor')."""

    confirm_ticks: int = Field(default=2, ge=1, le=50, description="sensor: consecutive ticks above")
    act_confirm_ticks: int = Field(default=1, ge=1, le=50, description="actuator: ticks above")
    clear_ticks: int = Field(default=50, ge=1, le=1000, description="ticks below to clear")
    clear_ratio: float = Field(
        default=0.2, gt=0.0, le=1.0, description="level statistics clear below this x threshold"
    )
    holdoff_ticks: int | None = Field(
        default=None, ge=0, le=500, description="sensor decisions held after an actuator "
        "transient (None: 30; envelope with the GLR 15 -- its sensor half of an actuator + "
        "sensor pair was found 0.33-0.36 s late with 30, docs/fd.md)")
    bias_floor: float = Field(
        default=0.002, gt=0.0, lt=0.3, description="accepted |bias| below which a sensor is healthy"
    )
    hold_max_ticks: int | None = Field(
        default=None, ge=1, le=500, description="longest hold of the sensor decisions (None: "
        "as holdoff_ticks)")
    clear_beta: float | None = Field(
        default=None, ge=0.0, lt=0.5, description="an actuator alarm also clears below l_beta "
        "with |beta_hat - baseline| inside this (None: 0.01 envelope, off in paper mode)")
    act_veto_max: float | None = Field(
        default=None, gt=1.0, description="d_beta above this x l_beta is an actuator fault "
        "whatever the GLR's sensors say (None: 20 envelope, never in paper mode)")
    dominance: float | None = Field(
        default=None, ge=1.0, description="in a fast speed change a GLR sensor candidate must be "
        "this many times the runner-up (None: 2 envelope, 1 = off in paper mode)")
    hold_after_clear: bool | None = Field(
        default=None, description="hold and re-arm the sensor decisions after an actuator "
        "alarm clears (None: envelope yes, paper no)")
    bias_fail_in_actuator_fault: bool | None = Field(
        default=None, description="may a bias estimate fail a sensor while an actuator fault "
        "is detected or held? (None: envelope no -- the deviation is the actuator's --, paper "
        "yes)")
    pam_settle: bool | None = Field(
        default=None, description="PAM names no other sensor for holdoff_ticks after it named "
        "one (None: envelope yes, paper no)")
    rpm_bias_fail: bool = Field(
        default=True, description="may a bias estimate fail the RPM sensor, the controlled "
        "variable's own? (implausible samples fail any sensor)")
    max_failed: int | None = Field(
        default=None, ge=1, le=5, description="most sensors a bias estimate may fail (None: 2 "
        "envelope, 5 paper)")
    resync_settle_s: float = Field(
        default=0.3, ge=0.0, le=10.0, description="after a re-synchronisation (a gap in the "
        "samples: EcuCore.resync) no fault is newly decided, counted or cleared, and no bias "
        "fails a sensor, for this long: the estimates re-converge and the statistics' windows "
        "refill with their innovations (plus three time constants of the slowest known "
        "sensor lag, dynamics: its reading catching up); over the envelope the time counts only while the "
        "estimated speed changes slower than health.steady_rate_rpm_s (a recovery from idle "
        "is a transient the on-board model follows only roughly)")
    resync_max_s: float = Field(
        default=5.0, ge=0.0, le=60.0, description="the longest such hold-off, however fast the "
        "speed changes")


class ValveConfig(_Strict):
    """Metering-valve monitoring (ecu/fd/valve.py): the applied fuel against the commands."""

    enabled: bool = Field(default=True, description="judge the valve's servo error (needs the "
                          "plant's applied fuel; without it nothing is judged)")
    tol_abs: float = Field(default=0.5, gt=0.0, description="servo error allowed, g/s ...")
    tol_rel: float = Field(default=0.01, ge=0.0, lt=0.5, description="... plus this x command")
    window: int = Field(default=3, ge=1, le=20, description="the last commands any of which may "
                        "be in force (a late command is an older one)")
    confirm_ticks: int = Field(default=5, ge=1, le=100, description="mismatched ticks: failed")
    clear_ticks: int = Field(default=20, ge=1, le=1000, description="matching ticks: follows")


class ReadingConfig(_Strict):
    """A sensor's reading judged by itself (ecu/fd/reading.py): frozen, or noisier than the
    sensor is. Sigma is each sensor's design noise (``measurement_std`` x nominal)."""

    enabled: bool | None = Field(default=None, description="None: on with the envelope ECU, "
                                 "off with the paper's design (which stays the paper's)")
    stuck_tol: float = Field(default=0.01, gt=0.0, le=0.1, description="a repeat: consecutive "
                             "samples within this x sigma")
    stuck_ticks: int = Field(default=5, ge=2, le=100, description="repeats in a row: stuck")
    window: int = Field(default=20, ge=5, le=500, description="ticks of the clear's and the "
                        "scale's variance ratio")
    clip: float = Field(default=4.0, gt=1.0, description="clip of each normalised second "
                        "difference, sigmas")
    noise_ratio: float = Field(default=9.0, gt=1.0, description="the CUSUM's variance ratio "
                               "(3x the sensor's own noise std)")
    noise_h: float = Field(default=30.0, gt=0.0, description="the CUSUM's alarm level")
    noise_clear: float = Field(default=3.0, gt=1.0, description="variance ratio: quiet again")
    hold_ticks: int = Field(default=10, ge=0, le=200, description="ticks without evidence after "
                            "the engine's transient (several sensors beyond their noise at once)")
    clear_ticks: int = Field(default=20, ge=1, le=1000, description="ticks below (moving, "
                             "for a stuck one): the fault has cleared")
    learn_s: float = Field(default=3.0, ge=0.0, description="the sensors' own noise is learned "
                           "first (the engine's process noise and fuel chatter show in every "
                           "reading); nothing is judged noisy meanwhile")
    tau_learn_s: float = Field(default=0.5, ge=0.05, description="its time constant meanwhile")
    tau_s: float = Field(default=10.0, ge=0.05, description="... and after (never while noisy)")
    max_baseline: float = Field(default=25.0, gt=1.0, description="the most a healthy sensor's "
                                "own noise may be, x the design variance (T4 measured 5-9)")
    inflate: bool = Field(default=True, description="a noisy sensor's R times its estimated "
                          "variance ratio in the actuator filter and the robust KF (a core's "
                          "own estimators: a batch shares R)")

    @model_validator(mode="after")
    def _consistent(self) -> ReadingConfig:
        if not self.noise_clear < self.noise_ratio:
            raise ValueError(f"reading.noise_clear ({self.noise_clear}) must be below "
                             f"reading.noise_ratio ({self.noise_ratio})")
        chance = (0.56 * self.stuck_tol) ** self.stuck_ticks  # a healthy sensor "stuck"
        if chance > 1e-9:
            raise ValueError(f"reading.stuck_tol ({self.stuck_tol}) and reading.stuck_ticks "
                             f"({self.stuck_ticks}) name a healthy sensor stuck with probability "
                             f"{chance:.1e} a tick (at most 1e-9: fewer ticks need a smaller tol)")
        return self


class PlausibilityConfig(_Strict):
    """What each sensor can physically read (ecu/fd/failure.py), in SENSORS order
    [RPM rpm, P2 hPa, T2 degC, P4 hPa, T4 degC]. Ranges: the sensors' spans (the DBC's wire
    ranges, which are wider, are checked on receipt; absolute-pressure spans start at 0: the
    paper's linear model takes P4 down to 230 hPa at a 50 % loss). Rates, per second, between
    consecutive samples: about 3x the fastest step either plant makes (the paper's linear model
    moves P4 by 1 600 hPa and RPM by 1 100 rpm in one tick at a fuel step; the CLM's quasi-steady
    gas path moves P2 by 780 hPa at a 70 % loss and T4 by 1 100 degC when it clears at full
    fuel), so that only what no engine model does is refused."""

    lo: tuple[float, float, float, float, float] = (0.0, 0.0, -60.0, 0.0, -60.0)
    hi: tuple[float, float, float, float, float] = (40000.0, 8000.0, 450.0, 5000.0, 1500.0)
    rate: tuple[float, float, float, float, float] = (3.5e5, 2.5e5, 3.0e4, 5.0e5, 3.5e5)
    noise_sigmas: float = Field(default=8.0, gt=0.0, description="rate check margin, sigmas")
    fail_ticks: int = Field(default=10, ge=1, le=1000,
                            description="implausible samples in a row that fail a sensor")
    max_bias: float = Field(default=0.1, gt=0.0, le=0.3,
                            description="largest |bias| that is a bias (fraction of nominal)")


class ProtectionConfig(_Strict):
    """FADEC protection (ecu/protection.py, limits in turbojet_shared/data/limits.toml)."""

    enabled: bool | None = Field(default=None, description="None: on in every design (the "
                                 "paper's: the overspeed and T4 regulators only)")
    limits_path: str | None = Field(default=None, description="limits file (default shipped)")
    saturated_margin_rpm: float = Field(default=100.0, ge=0.0,
                                        description="reference beyond achievable by this")
    saturated_ticks: int = Field(default=20, ge=1, description="for this long: SATURATED")


class HealthConfig(_Strict):
    """The learned fuel-path baseline (ecu/fd/health.py; envelope mode)."""

    learn_s: float = Field(default=3.0, ge=0.0, le=60.0, description="learning after start, s")
    tau_learn_s: float = Field(default=0.3, gt=0.0, description="time constant while learning")
    tau_s: float = Field(default=2.0, gt=0.0, description="tracking time constant, s")
    limit: float = Field(default=0.3, gt=0.0, lt=1.0, description="largest |baseline| (health)")
    beta_min: float = Field(default=-0.5, ge=-1.0, le=0.0,
                            description="lower bound of beta_hat used (more fuel than designed)")
    components: bool = Field(default=True, description="estimate component health (envelope "
                             "data with health.toml): ecu/fd/health.py ComponentHealth")
    p0_components: float = Field(default=0.03, gt=0.0, le=0.2,
                                 description="prior std of each health parameter")
    q_components_learn: float = Field(default=1e-3, gt=0.0, description="random-walk std per "
                                      "tick while learning")
    q_components: float = Field(default=5e-8, gt=0.0, description="random-walk std per tick "
                                "after learning (a time constant of tens of seconds)")
    components_limit: float = Field(default=0.1, gt=0.0, le=0.2,
                                    description="largest |health parameter|")
    degraded_level: float = Field(default=0.01, gt=0.0, le=0.5, description="a health "
                                  "parameter beyond this annunciates a degraded engine")
    steady_rate_rpm_s: float = Field(default=2000.0, gt=0.0, description="component health is "
                                     "learned only while the speed changes slower than this")
    settle_s: float = Field(default=0.5, ge=0.0, description="and this long after a fault, a "
                            "hold or a faster change")


class DynamicsConfig(_Strict):
    """The hardware dynamics the ECU's on-board model is given (ecu/core.py, docs/fd.md "Known
    dynamics"): the fuel system between the metering valve and the burner (first-order lag
    after a transport delay), and the sensors' time constants (P2/P4 transducers, the T4
    thermocouple). Data-sheet values the ECU is told, never measured from the plant's truth;
    ``None``: what the rig states for its plant (``turbojet``'s commands give the plant's
    values, :func:`turbojet.sim.told_hardware`), else none (the paper's Sec. 2.2)."""

    fuel_lag_s: float | None = Field(default=None, ge=0.0, le=0.5)
    fuel_delay_s: float | None = Field(default=None, ge=0.0, le=0.1)
    t4_lag_s: float | None = Field(default=None, ge=0.0, le=5.0)
    p_lag_s: float | None = Field(default=None, ge=0.0, le=0.5)
    completion_error: float = Field(
        default=0.2, ge=0.0, le=5.0, description="a lagging sensor's reading is completed by "
        "the model's prediction of what its lag holds back; its variance grows by (this x that "
        "part)^2, held at its peak and decaying with the lag (0: trusted exactly)")
    slow_lag_std: float = Field(
        default=0.0025, ge=0.0, le=0.05, description="a sensor lagging by more than 5 ticks "
        "(the thermocouple) reads the model's error low-passed by its lag, a coloured "
        "residual: its measurement variance grows by (this x nominal)^2")

    def values(self) -> tuple[float, float, float, float]:
        """(fuel lag, fuel delay, T4 lag, P lag), None taken as 0."""
        return tuple(0.0 if v is None else v for v in  # type: ignore[return-value]
                     (self.fuel_lag_s, self.fuel_delay_s, self.t4_lag_s, self.p_lag_s))


class SMCConfig(_Strict):
    """Integral sliding-mode controller (Eq. 28-37, Appendix A); docs/ftc.md for each value."""

    phi: float | None = Field(default=None, lt=0.0, description="reaching rate of s (rad/s); "
                              "None: the envelope folder's design.toml, else -45")
    rho: float = Field(default=1.0, ge=0.0, description="unit-vector gain (g/s)")
    boundary: float = Field(default=100.0, gt=0.0, description="boundary layer width on s")
    q_integral: float = Field(default=1e-2, gt=0.0)
    q_rpm: float = Field(default=1e-2, gt=0.0)
    q_other: float = Field(default=1e-6, gt=0.0)
    beta_max: float = Field(default=0.8, gt=0.0, lt=1.0, description="bound on beta_hat")
    kappa: float = Field(default=0.0, ge=0.0, description="state-dependent part of rho")
    design_rpm: float = Field(default=27000.0, gt=0.0,
                              description="envelope mode: the bank model the SMC is designed on")


class FlameoutConfig(_Strict):
    """Flameout annunciation (ecu/fd/flameout.py; docs/ftc.md "Flameout"): the combustor out
    is told from a sensor fault by T4 - T2 and the speed running down."""

    enabled: bool | None = Field(default=None, description="None: on with the envelope ECU "
                                 "(the paper's linear model has no combustor to go out)")
    dt_lit: float = Field(default=100.0, gt=0.0, description="T4 - T2 below this (K): the "
                          "burner may be out (lit: >= ~165 K at the lean limit, unlit: <= 0)")
    confirm_ticks: int = Field(default=3, ge=1, le=100, description="ticks in a row of that, "
                               "with the speed down, confirm it")
    drop_rpm: float = Field(default=300.0, gt=0.0, description="the measured speed fell by "
                            "more than this over those ticks ...")
    sub_idle_rpm: float = Field(default=10000.0, ge=0.0, description="... or is below this")


class EcuConfig(_Strict):
    """All of the ECU core's configuration."""

    controller: Literal["pi", "pi-rec", "smc"] = Field(
        default="smc", description="smc: integral SMC with FTC; pi: the paper's baseline on "
        "the raw RPM; pi-rec: PI on the reconstructed RPM")
    ftc: bool = True
    sensor_fd: Literal["glr", "pam"] = "glr"
    pi: PIConfig = PIConfig()
    actuator_fd: ActuatorFDConfig = ActuatorFDConfig()
    glr: GLRConfig = GLRConfig()
    pam: PAMConfig = PAMConfig()
    supervisor: SupervisorConfig = SupervisorConfig()
    health: HealthConfig = HealthConfig()
    plausibility: PlausibilityConfig = PlausibilityConfig()
    valve: ValveConfig = ValveConfig()
    reading: ReadingConfig = ReadingConfig()
    flameout: FlameoutConfig = FlameoutConfig()
    protection: ProtectionConfig = ProtectionConfig()
    smc: SMCConfig = SMCConfig()
    dynamics: DynamicsConfig = DynamicsConfig()
    model_path: str | None = Field(default=None, description="design model file (default shipped)")
    ecu_model: Literal["paper", "envelope"] = Field(
        default="paper",
        description="paper: the one linear model of model_path; envelope: the hybrid KF on the "
        "CLM-derived bank and on-board model of envelope_dir (ecu/schedule.py)")
    envelope_dir: str | None = Field(default=None, description="bank + quasi_steady.toml folder "
                                     "(default: the shipped turbojet_shared/data/envelope)")
    process_std: float = Field(default=0.0004, ge=0.0, description="design noise, x nominal")
    measurement_std: float = Field(default=0.0004, gt=0.0, description="design noise, x nominal")

    def resolved(self) -> EcuConfig:
        """The mode-dependent defaults made concrete (fields left None): the paper's values in
        ``paper`` mode, so that every result of the paper mode stays as it was; in
        ``envelope`` mode the refinements of docs/fd.md ("Over the envelope"): refined
        estimates, and a PAM window of 10 (with the paper's 5, a 1 % bias at 19 000 rpm takes
        0.27 s to cross the threshold: P_tau cannot fall below the random-walk tuning), and the
        fault-state logic that clears (docs/fd.md "Faults that come and go")."""
        env = self.ecu_model == "envelope"
        pam = self.pam if self.pam.window is not None else self.pam.model_copy(
            update={"window": 10 if env else 5})
        glr = self.glr.model_copy(update={
            k: env for k in ("refine", "compensate_actuator_filter") if getattr(self.glr, k) is None})
        sv = self.supervisor
        defaults = {"clear_beta": 0.01 if env else 0.0,
                    "act_veto_max": 20.0 if env else float("inf"),
                    "max_failed": 2 if env else 5, "dominance": 2.0 if env else 1.0,
                    "hold_after_clear": env, "bias_fail_in_actuator_fault": not env,
                    "pam_settle": env}
        hold = 15 if env and self.sensor_fd == "glr" else 30
        defaults["holdoff_ticks"] = hold
        defaults["hold_max_ticks"] = sv.holdoff_ticks if sv.holdoff_ticks is not None else hold
        sv = sv.model_copy(update={k: v for k, v in defaults.items() if getattr(sv, k) is None})
        return self.model_copy(update={"pam": pam, "glr": glr, "supervisor": sv})
