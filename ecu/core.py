"""The ECU core: estimators -> supervisor -> controller (paper Fig. 2) as one pure step.

``EcuCore.step(y, t, u_applied)`` takes the five measured sensors (absolute units) at sample
time ``t`` and the fuel the plant applied over the interval that ended at ``t`` (as a FADEC reads
its metering-valve position; ``None``: its own last command), and returns the absolute fuel
command and the tick's :class:`~ecu.status.EcuStatus`. The known hardware dynamics
(``EcuConfig.dynamics``) are part of its on-board model: the estimators get the burner-side
fuel of the valve's (:class:`~turbojet_shared.dynamics.FuelSystem`) and the lagging sensors'
readings completed by the model's prediction of what their lag still holds back. No I/O, no clock: the offline simulator,
the Monte Carlo and the 100 Hz CAN process all drive this object.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from ecu.config import DEFAULT_SMC_PHI, PAPER_PI_KI, PAPER_PI_KP, EcuConfig, ReadingConfig
from ecu.control.pi import PIController
from ecu.control.smc import IntegralSMC
from ecu.fd.actuator import ActuatorFD
from ecu.fd.failure import SensorFailure
from ecu.fd.flameout import FlameoutMonitor
from ecu.fd.glr import GLRBank, RobustKF
from ecu.fd.health import ComponentHealth, HealthBaseline
from ecu.fd.pam import PAMFilter
from ecu.fd.reading import ReadingMonitor
from ecu.fd.supervisor import Supervisor
from ecu.fd.thresholds import resolved_thresholds
from ecu.fd.valve import ValveMonitor
from ecu.protection import Limiter, LinearProtection, Protection, load_limits
from ecu.schedule import DesignSchedule
from ecu.status import EcuStatus, Isolated, Mode
from turbojet_shared.dynamics import FuelSystem, first_order_coefficient
from turbojet_shared.envelope import DesignValues, HealthSensitivity, load_envelope
from turbojet_shared.model import SENSORS, DiscreteModel, load_model
from turbojet_shared.scenario import Reference

#: the limit loops that hold the fuel below the speed loop's demand (SATURATED's evidence)
_UPPER_LOOPS = (Limiter.ACCEL, Limiter.OVERSPEED, Limiter.T4, Limiter.ACCOMMODATION)

#: after a re-synchronisation's hold-off, for this long an actuator decision (a loss found
#: or cleared) re-solves the speed loop's integrator for the fuel applied (s): a loss present
#: at the resync is decided as the hold-off ends (act_confirm ticks)
RETRACK_AFTER_S = 0.2
#: the change of the loss in use, as a hold-off lets the held one go, that re-solves the speed
#: loop's integrator for the applied fuel (below it the loop absorbs the change itself)
RELEASE_RETRACK_BETA = 0.01

__all__ = ["EcuCore", "Estimators", "design_model", "make_estimators", "make_failure",
           "with_design_values"]


def design_model(config: EcuConfig, ts: float) -> DiscreteModel:
    """The ECU's design model (its own copy, configured apart from the plant's truth model)."""
    return load_model(config.model_path).discretize(ts)


#: The four estimators of a core: actuator filter, robust KF, GLR bank, PAM filter (each one
#: run's, or a run's row of a batch: :mod:`ecu.batch`).
Estimators = tuple[ActuatorFD, RobustKF, GLRBank, PAMFilter]


def make_estimators(model: DiscreteModel, config: EcuConfig, schedule: DesignSchedule | None,
                    batch: int | None = None) -> Estimators:
    """The estimators of ``config`` (resolved) for one run or a batch of ``batch`` runs."""
    a, g, pm = config.actuator_fd, config.glr, config.pam
    q_x = np.diag((config.process_std * model.x0) ** 2)
    r = np.diag((config.measurement_std * model.y0) ** 2)
    n_health = (len(schedule.health.params)
                if schedule is not None and schedule.health is not None else 0)
    fuel_lag, fuel_delay, _, _ = config.dynamics.values()
    return (
        ActuatorFD(model, q_x * a.q_state_scale, r, q_beta=a.q_beta, lam=a.lam,
                   window=a.window, schedule=schedule, batch=batch, n_health=n_health,
                   p0_health=config.health.p0_components, fuel_lag_s=fuel_lag,
                   fuel_delay_s=fuel_delay),
        RobustKF(model, q_x, r, scale_floor=g.scale_floor,
                 gate=float(chi2.ppf(0.999, model.p)), schedule=schedule, batch=batch),
        GLRBank(model, g.window, schedule=schedule, batch=batch),
        PAMFilter(model, q_x, r, a_f=pm.a_f, q_tau=pm.q_tau, lam=pm.lam, window=pm.window,
                  schedule=schedule, batch=batch),
    )


def make_failure(model: DiscreteModel, config: EcuConfig,
                 batch: int | None = None) -> SensorFailure:
    """The plausibility checks of ``config`` (resolved) for one run or a batch of runs."""
    pl = config.plausibility
    return SensorFailure(
        np.array(pl.lo), np.array(pl.hi), np.array(pl.rate),
        config.measurement_std * np.abs(model.y0), model.ts,
        fail_ticks=pl.fail_ticks, max_bias=pl.max_bias, noise_sigmas=pl.noise_sigmas,
        batch=batch)


def make_reading(noise: NDArray[np.float64], rc: ReadingConfig, ts: float) -> ReadingMonitor:
    """The reading checks of ``rc`` for sensors of noise std ``noise`` (p,)."""
    return ReadingMonitor(noise, stuck_tol=rc.stuck_tol, stuck_ticks=rc.stuck_ticks,
                          window=rc.window, clip=rc.clip, noise_ratio=rc.noise_ratio,
                          noise_h=rc.noise_h, noise_clear=rc.noise_clear,
                          clear_ticks=rc.clear_ticks, ts=ts, learn_s=rc.learn_s,
                          tau_learn_s=rc.tau_learn_s, tau_s=rc.tau_s, hold_ticks=rc.hold_ticks,
                          max_baseline=rc.max_baseline)


def with_design_values(config: EcuConfig, design: DesignValues | None = None) -> EcuConfig:
    """``config`` with the controller values it leaves None filled in: from the envelope
    folder's design values (``design.toml``: an engine of its own tuning, the physical rotor's
    SMC reaching rate and PI gains) where it has them, else the shipped ones (-45 rad/s, the
    paper's PI). The PI pair is taken as a unit: the folder's only when both gains are None
    (its kp and ki are tuned together); one gain given, the other is the paper's."""
    design = design or DesignValues()
    update = {}
    if config.smc.phi is None:
        phi = DEFAULT_SMC_PHI if design.smc.phi is None else design.smc.phi
        update["smc"] = config.smc.model_copy(update={"phi": phi})
    kp, ki = config.pi.kp, config.pi.ki
    if kp is None and ki is None and design.pi.kp is not None and design.pi.ki is not None:
        kp, ki = design.pi.kp, design.pi.ki
    if (kp, ki) != (config.pi.kp, config.pi.ki) or kp is None or ki is None:
        update["pi"] = config.pi.model_copy(update={
            "kp": PAPER_PI_KP if kp is None else kp, "ki": PAPER_PI_KI if ki is None else ki})
    return config.model_copy(update=update) if update else config


class EcuCore:
    """Pure ECU step: measurement and time in, fuel command and status out.

    Parameters
    ----------
    model:
        The design model the estimators and the SMC are built on.
    reference:
        RPM reference schedule (the ECU evaluates it at each tick's time).
    config:
        Controller and FD configuration.
    estimators, failure:
        The estimators and the plausibility checks to use (default: the core's own, one
        run's); a batch passes each core its row views of the batched ones (:mod:`ecu.batch`).
    """

    def __init__(self, model: DiscreteModel, reference: Reference, config: EcuConfig,
                 *, estimators: Estimators | None = None,
                 failure: SensorFailure | None = None) -> None:
        config = config.resolved()
        rpm0 = reference.at(0.0)
        config = with_design_values(config, DesignValues.load(config.envelope_dir)
                                    if config.ecu_model == "envelope" else None)
        if config.ecu_model == "envelope":
            bank, table = load_envelope(config.envelope_dir, model.ts)
            sens = (HealthSensitivity.load(config.envelope_dir) if config.health.components
                    else None)
            self.schedule = DesignSchedule(model, bank, table, rpm0, health=sens)
        else:
            self.schedule = DesignSchedule(model)
        sched = self.schedule
        self.model = model
        self.reference = reference
        self.config = config
        self.status = EcuStatus(
            controller=config.controller, ftc_enabled=config.ftc, sensor_fd=config.sensor_fd
        )
        self.thresholds = resolved_thresholds(config)
        self._y0 = model.y0  # the scale of sensor faults ("fraction of nominal")
        self._pi = PIController(
            kp=config.pi.kp, ki=config.pi.ki, ts=model.ts, fuel=model.fuel, u0=sched.u0
        )
        # the SMC's design model: the paper's; over the envelope the CLM's at its design speed
        # (one design, its closed loop checked against every model of the bank: docs/ftc.md)
        self.smc_model = (sched.bank.at(config.smc.design_rpm) if sched.scheduled else model)
        self._smc = (IntegralSMC(self.smc_model, config.smc) if config.controller == "smc"
                     else None)
        if self._smc is not None:
            x_start = sched.x0 - self.smc_model.x0 if sched.scheduled else None
            self._smc.reset(sched.u0, x_hat=x_start, rpm_ref=rpm0)
        sv = config.supervisor
        self._own_estimators = estimators is None
        if estimators is None:
            estimators = make_estimators(model, config, sched)
        self.actuator_fd, self.rkf, self.glr, self.pam = estimators
        # the nominal R of the lag completion's inflation (a core's own estimators only: a
        # batch shares one R over its runs, and refuses sensor lags)
        self._r_nominal = (np.diag(self.actuator_fd._r).copy() if self._own_estimators
                           else None)
        self.supervisor = Supervisor(
            thresholds=self.thresholds,
            method=config.sensor_fd,
            confirm_ticks=sv.confirm_ticks,
            act_confirm_ticks=sv.act_confirm_ticks,
            clear_ticks=sv.clear_ticks,
            holdoff=sv.holdoff_ticks,
            bias_floor=sv.bias_floor,
            clear_ratio=sv.clear_ratio,
            hold_max=sv.hold_max_ticks,
            clear_beta=sv.clear_beta,
            act_veto_max=sv.act_veto_max,
            dominance=sv.dominance,
            hold_after_clear=sv.hold_after_clear,
            floor_hysteresis=0.5 if config.glr.refine else 1.0,
            pam_settle=bool(sv.pam_settle),
        )
        hc = config.health
        pc = config.protection
        protect = True if pc.enabled is None else pc.enabled
        if not protect:
            self.protection = None
        elif sched.table is None:  # the paper's design: the limit regulators, no schedules
            self.protection = LinearProtection(load_limits(pc.limits_path), model)
        else:
            self.protection = Protection(load_limits(pc.limits_path), sched.table, model.fuel)
        self._short = 0
        #: the largest healthy effectiveness seen (the accommodation cap's, _healthy)
        self._healthy_max = 1.0
        self.health = (HealthBaseline(model.ts, learn_s=hc.learn_s, tau_learn_s=hc.tau_learn_s,
                                      tau_s=hc.tau_s, limit=hc.limit)
                       if sched.scheduled else None)
        self.components = (ComponentHealth(sched.health.params, learn_s=hc.learn_s,
                                           q_learn=hc.q_components_learn, q=hc.q_components,
                                           degraded=hc.degraded_level)
                           if sched.health is not None else None)
        self._settle = 0  # ticks until component health may be learned again
        self._rpm_est_prev = float(sched.x0[0])
        self._rpm_rate = 0.0
        self.mu_acc = np.zeros(model.p)  # accepted GLR biases, fraction of nominal
        self.refine = bool(config.glr.refine)
        # the actuator filter is fed the GLR's compensation (sensor_fd glr): an acceptance
        # corrects its state as the robust KF's (_accept_glr)
        self._compensate_act = (bool(config.glr.compensate_actuator_filter)
                                and config.sensor_fd == "glr" and self._own_estimators)
        if self._compensate_act:
            self.actuator_fd.record_gains(self.glr.L + 1)
        self._f_unit = np.zeros(model.p)  # a unit bias of one sensor (fraction of nominal)
        self.mu_ref = np.zeros(model.p)  # accepted + refined (= mu_acc without refinement)
        self._delta = np.zeros(model.p)
        self._y_dev = np.zeros(model.p)
        self._y_fd = np.zeros(model.p)
        self._y_glr = np.zeros(model.p)
        self._bias_sel = np.zeros(model.p)
        self._was_transient = False
        self._du_eff = 0.0  # effective fuel deviation over the last interval (an input)
        self._k = 0
        self._u_prev = sched.u0
        # -- the known hardware dynamics (docs/fd.md "Known dynamics")
        lag, delay, t4_lag, p_lag = config.dynamics.values()
        self.fuel_system = FuelSystem(1, model.ts, lag, delay)
        self.fuel_system.reset(sched.u0)
        # the loss is the valve's, upstream of the lag (plant_sim; docs/fd.md "Known
        # dynamics"): the estimators that take the confirmed loss as known get the lag of the
        # effective valve; the actuator filter carries the lag's state itself
        self._lag_state = lag > 0.0
        self._fuel_eff = FuelSystem(1, model.ts, lag, delay)
        self._fuel_eff.reset(sched.u0)
        self._fuel_buf = np.empty(1)
        self._u_in = sched.u0  # the burner-side fuel the estimators get (u_{k-1} of Eq. 22-26)
        taus = np.array([0.0, p_lag, 0.0, p_lag, t4_lag])
        self._lagged = np.flatnonzero(taus > 0.0)
        self._lag_a = np.array([first_order_coefficient(model.ts, tau) for tau in taus])
        self._s_pred = np.zeros(model.p)  # the model's prediction of the lagging readings
        self._y_moved = np.zeros((2, model.p))  # the prediction before/after an estimate reset
        self._held = np.zeros(model.p)  # what the lags held back last tick (y_hat - s_hat)
        self._s_rebase = False  # the estimates were re-based: s_hat keeps what is held back
        self._completing = False  # this tick's lag completion added what the lags hold back
        self._completion_released = False  # a hold-off just ended: distrust the completion once
        self._kappa = config.dynamics.completion_error
        self._consider = (config.glr.health_uncertainty
                          if self.components is not None and self._own_estimators else 0.0)
        nq = 0 if sched.health is None else len(sched.health.params)
        self._hy = np.zeros((model.p, nq))
        self._h_off = np.zeros((model.n, nq))
        self._y_hat = np.zeros(model.p)
        slow = taus > 5.0 * model.ts
        self._slow_var = np.where(slow, (config.dynamics.slow_lag_std * model.y0) ** 2, 0.0)
        self._lag_a2 = self._lag_a[self._lagged] ** 2  # the peak's decay per tick
        self._held_var = np.zeros(self._lagged.size)  # its peak-held variance, lagged channels
        self._r_fixed = (None if self._r_nominal is None
                         else self._r_nominal[self._lagged] + self._slow_var[self._lagged])
        self._y_lag = np.zeros(model.p)
        self._s_started = False
        self._y_frame = sched.y0  # y0 of this tick's frame (view; the paper's: fixed)
        self.failure = make_failure(model, config) if failure is None else failure
        vc = config.valve
        self.valve = (ValveMonitor(tol_abs=vc.tol_abs, tol_rel=vc.tol_rel, window=vc.window,
                                   confirm=vc.confirm_ticks, clear=vc.clear_ticks)
                      if vc.enabled else None)
        self._valve_failed = False
        rc = config.reading
        on = sched.scheduled if rc.enabled is None else rc.enabled
        self.reading = (make_reading(config.measurement_std * np.abs(model.y0), rc, model.ts)
                        if on else None)
        self._reading_was = np.zeros((2, model.p), dtype=bool)
        fc = config.flameout
        self.flameout = (FlameoutMonitor(dt_lit=fc.dt_lit, confirm_ticks=fc.confirm_ticks,
                                         drop_rpm=fc.drop_rpm, sub_idle_rpm=fc.sub_idle_rpm)
                         if (sched.scheduled if fc.enabled is None else fc.enabled) else None)
        self._nan_y = np.full(model.p, np.nan)
        self._suspect = False  # this tick: the flameout check suspects the burner is out
        self._held_ring = np.zeros(50, dtype=bool)  # ticks an upper limit loop held the fuel
        self._held_i = 0
        self._held_n = 0
        # the R each tick starts from: nominal, the lagged channels' completion variance; a
        # noisy sensor's times its variance ratio (a core's own estimators only)
        self._inflate = bool(on and rc.inflate and self._own_estimators)
        self._r_base = None if self._r_nominal is None else self._r_nominal.copy()
        self._r_scaled = np.zeros(model.p, dtype=bool)  # channels whose R is scaled now
        self._y_use = np.zeros(model.p)  # the measurement the estimators get
        self._y_pred = np.zeros(model.p)
        self._unused = np.zeros(model.p, dtype=bool)
        self._fail_ok = np.ones(model.p, dtype=bool)
        self._pam_free = np.zeros(model.p, dtype=int)  # ticks PAM's held tau may move again
        self._pam_moving = np.zeros(model.p, dtype=bool)
        self._bias_chk = np.zeros(model.p)
        self._x_smc = np.zeros(model.n)  # the SMC's state: deviation from its design point
        # -- re-synchronisation after a gap in the samples (:meth:`resync`)
        self._resync_pending = False  # at the next step
        self._resync_now = False  # this tick re-synchronises
        self._resync_hold = 0  # ticks the fault decisions still wait (at a steady speed)
        self._resync_cap = 0  # ... and at most
        self._beta_hold: float | None = None  # the loss in use before the gap, held meanwhile
        self._retrack_left = 0  # ticks after a hold-off in which a loss decided re-tracks
        self._retrack_now = False
        self._rebase_pending = False  # the compensation stepped just after a hold-off: re-base
        self._bias_was = np.zeros(model.p)  # the compensation before this tick's decisions
        self._rebase_mask = np.zeros(model.p, dtype=bool)  # the sensors a rebase concerns
        self._rebase_now = False
        self._commanded = True  # this tick's fuel answers our commands
        self._t_start: float | None = None  # sample time of the core's first step
        self._t_age = 0.0  # this tick's time since then (what the health learning counts)
        self._sel = np.array([int(np.flatnonzero(row)[0]) for row in model.C])  # y_i = x_sel[i]

    def _limit(self, u: float) -> float:
        """The actuator's limits, applied by the ECU too so that command = applied fuel."""
        return self.model.fuel.clamp(u, self._u_prev, self.model.ts)

    def step(self, y: NDArray[np.float64], t: float,
             u_applied: float | None = None, commanded: bool = True
             ) -> tuple[float, EcuStatus]:
        """One control period at sample time ``t`` with measurement ``y`` (shape (5,)).

        ``u_applied``: the fuel the metering valve delivered over [t - Ts, t) as the plant reports
        it (``PLANT_APPLIED.FuelApplied``). Every estimator predicts with it (Eq. 6, 36, 58's
        u_{k-1}), and the actuator rate limit counts from it, so a command that reached the
        plant late is a known delay, not a fault. ``None`` (or non-finite): the core's own last
        command, which is what the plant applies when every command arrives in time.
        ``commanded``: that fuel answers the ECU's commands (``PLANT_APPLIED.Source`` COMMAND
        or LATE); False while the plant holds or runs its fail-safe schedule -- the valve
        monitor (:mod:`ecu.fd.valve`) does not judge a fuel nobody commanded.

        The tick has three phases -- :meth:`prepare` (the estimators' inputs), the estimators'
        steps, :meth:`conclude` (supervisor, reconstruction, control, status) -- so that a
        batch of runs (:class:`ecu.batch.EcuBatch`) runs the same two per-run phases around
        one batched step of the estimators.
        """
        fo = self.flameout
        refuted = False
        if fo is not None:
            was = fo.flameout
            if fo.check(y, trusted=not self._flameout_blind()):
                return self._flamed_out(y, t, u_applied)
            refuted = was  # a false annunciation the engine refuted
        resync = self._resync_now = self._resync_pending
        if resync:  # the histories of the last interval's fuel, before prepare uses them
            self._resync_inputs(u_applied)
        self._rebase_now = self._rebase_pending and not resync
        if resync or self._rebase_now:  # before prepare: the robust KF's input carries it
            self._restart_refinement(fold=resync)
        y_use = self.prepare(y, t, u_applied, commanded)
        if resync:
            self._resync_estimators()
        elif self._rebase_now:
            self._rebase_estimators()
        self._resync_pending = self._rebase_pending = False
        if refuted:  # control resumes bumpless (after prepare: the tick's events and fuel)
            self._resume_after_flameout(t)
        if self.schedule.scheduled:
            self._track_rate()
        if self.components is not None:
            self._health_policy(self._t_age)
        self.actuator_fd.step(self._y_fd, self._u_in)
        if self.health is not None:  # frozen while a fault or a transient is on
            dec = self.supervisor.out
            self.health.update(self.actuator_fd.beta_hat, self._t_age,  # nor re-converging
                               frozen=dec.act_detected or dec.act_transient
                               or self.settling)
        if self.components is not None:
            self._health_judge(self._t_age)
        if self._consider > 0.0:
            self._health_cov()
        self.rkf.step(self._y_glr, self._du_eff)
        self.glr.step(self.rkf, self._u_in)
        self.pam.step(self._y_dev, self._du_eff)
        return self.conclude(y_use, t)

    def prepare(self, y: NDArray[np.float64], t: float,
                u_applied: float | None = None, commanded: bool = True) -> NDArray[np.float64]:
        """Phase 1 of :meth:`step`: plausibility, the frame, and the estimators' inputs
        (``_y_fd``, ``_y_glr``, ``_y_dev``, ``_u_prev``, ``_u_in``, ``_du_eff``); returns the
        measurement as used (lag-completed, implausible samples substituted)."""
        st = self._begin_tick(t, u_applied)
        self._commanded = commanded
        if self.valve is not None:  # the servo error: is the applied fuel one we commanded?
            judged = commanded and not (self._resync_pending or self.settling)
            self._valve_failed, was = self.valve.check(u_applied if judged else None)
            if self._valve_failed != was:
                st.events.append(("fault_detected" if self._valve_failed else "fault_cleared",
                                  "valve"))
        if self.fuel_system.active:  # the burner's fuel over the interval, as the model has it
            self._fuel_buf[0] = self._u_prev
            self._u_in = float(self.fuel_system.step(self._fuel_buf)[0])
        else:
            self._u_in = self._u_prev
        if self._lag_state:
            self.actuator_fd.fuel_input(self._u_prev)
        u_prev = self._u_in
        sched = self.schedule
        if sched.scheduled:  # this tick's frame at the speed estimated last tick
            rho = sched.x0[0] + self.actuator_fd.x_hat[0]
            if self._resync_pending and np.isfinite(y[0]) and not self.failure.failed[0]:
                rho = float(y[0])  # after a gap: the speed measured now
            sched.update(rho)
            if self._resync_pending:  # the frame's jump is no acceleration of the engine
                self._rpm_est_prev, self._rpm_rate = sched.rho, 0.0
        y0 = self._y0
        dec = self.supervisor.out
        # -- plausibility: a sample the engine cannot produce is replaced by the model's
        # prediction (with the bias in use), a sensor that keeps producing them has failed;
        # judged on the sensor's own reading (a lag's completion is the model's, not the
        # sensor's: its jumps at a loss are no implausible samples)
        self._unused[:] = self.failure.check(y)
        self._suspect = suspect = self.flameout is not None and self.flameout.suspect
        if self.reading is not None:  # a frozen reading is not used either (not latched)
            # a burner that may be out is no evidence about the readings (a missing sample),
            # nor is the engine recovering from a gap while the decisions settle
            blind = suspect or self.settling or self._resync_pending
            self._unused |= self.reading.check(self._nan_y if blind else y)
            self._reading_events(st)
        if self._lagged.size:
            y = self._complete_lags(y, u_prev, self._t_age)
        if self._inflate:
            self._scale_r()
        y = self._substitute(y, self._unused, u_prev)
        np.subtract(y, self._y_frame, out=self._y_dev)
        # -- estimators (Fig. 2): each sees the faults the supervisor has already confirmed
        beta_acc = self._beta_confirmed(dec)
        if self._lag_state:
            self._fuel_buf[0] = (1.0 - beta_acc) * self._u_prev
            self._du_eff = float(self._fuel_eff.step(self._fuel_buf)[0]) - self.schedule.u0
        else:
            self._du_eff = (1.0 - beta_acc) * u_prev - self.schedule.u0
        np.multiply(self._bias_sel, y0, out=self._y_fd)
        np.subtract(self._y_dev, self._y_fd, out=self._y_fd)
        if self.health is not None:
            self.actuator_fd.beta_ref = self.health.beta_b
        np.multiply(self.mu_acc, y0, out=self._y_glr)
        np.subtract(self._y_dev, self._y_glr, out=self._y_glr)
        return y

    def conclude(self, y: NDArray[np.float64], t: float) -> tuple[float, EcuStatus]:
        """Phase 3 of :meth:`step`, after the estimators' steps: decisions, compensation,
        reconstruction, control and status."""
        st = self.status
        sched = self.schedule
        y0 = self._y0
        u_prev = self._u_prev  # the valve's position (the limit loops judge the valve)
        health = self.health
        # -- supervisor
        beta_hat = self.actuator_fd.beta_hat
        settling = self.settling
        released = False  # the hold-off ends this tick (the held loss is let go)
        if settling:
            self._resync_cap -= 1
            if not (sched.scheduled
                    and abs(self._rpm_rate) > self.config.health.steady_rate_rpm_s):
                self._resync_hold -= 1
            if not self.settling:
                st.events.append(("resync_settled", "supervisor"))
                released = True
                self._completion_released = True
                self._retrack_left = round(RETRACK_AFTER_S / self.model.ts)
        elif self._retrack_left > 0:
            self._retrack_left -= 1
        dec = self.supervisor.step(
            self.actuator_fd.d_beta, self.glr.ratio,
            self.mu_ref if self.refine else self.mu_acc, self.pam.d_tau,
            suppress=(health is not None and health.learning) or self._suspect or settling,
            beta_rel=beta_hat if health is None else health.relative(beta_hat),
            fast=abs(self._rpm_rate) > self.config.health.steady_rate_rpm_s,
        )
        # the loss the speed loop is reconfigured with changes as the hold-off of a
        # re-synchronisation ends: the fuel applied at the resync already held it (the loss
        # was there, accommodated by whoever commanded then), so the integrator is solved for
        # that fuel again with the new loss -- not doubled by it (a joined core with the paper's
        # 50 % loss on the valve: 436 g/s demanded, 880 rpm over the reference at the T4 limit
        # for 6 s while e_r unwound)
        self._retrack_now = (self._retrack_left > 0 or settling) and any(
            t == "actuator" for _, t in dec.events)
        if dec.accept_glr >= 0:
            self._accept_glr(dec.accept_glr)
        if health is not None and ("fault_detected", "actuator") in dec.events:
            health.rollback()  # what the baseline absorbed of the loss before it was found
        if self._was_transient and not dec.act_transient:
            # re-arm the sensor FD after an actuator transient: its innovations were the
            # actuator's, not evidence about the sensors
            self.pam.reset_tau(~dec.sensor_faulty)
            self.glr.restart()
        if self.refine:
            # an actuator transient's innovations are the actuator's (Assumption 1): no
            # evidence about an accepted bias either -- the refinement sums nothing through
            # the hold, its first tick taken out again (seed 1240: a 39 % loss and a -1.71 % T2
            # bias in one tick, T2 accepted at -1.86 %, refined on the loss's residual to
            # -4.8 % within 0.14 s, and the compensation's error named T4 for 19 s). Paused,
            # not restarted: restarted at every hold (each reference step) the refinement had
            # a short memory and followed a worn engine's local mismatch (seed 3006: T2 named)
            if dec.act_transient and not self._was_transient:
                self.glr.unrefine_last_tick()
            self.glr.refine_paused = dec.act_transient
        self._was_transient = dec.act_transient
        if settling or self._retrack_left > 0:  # a filter re-converging is no evidence about
            self._restart_refinement(fold=False)  # an accepted bias (nor just after: above)
        if self.refine:
            np.add(self.mu_acc, self.glr.residual(self._delta), out=self.mu_ref)
        else:
            self.mu_ref[:] = self.mu_acc
        np.multiply(self.mu_ref if self.config.sensor_fd == "glr" else self.pam.tau_hat,
                    self._bias_fail_allowed(dec), out=self._bias_chk)
        if self.config.sensor_fd != "glr":
            self._bias_chk *= dec.sensor_faulty
        if self._suspect or settling:
            # T4 collapsing with the flame is no bias to fail it on; nor are the estimates
            # re-converging after a gap
            self._bias_chk[:] = 0.0
        self.failure.check_bias(self._bias_chk)
        for i in self.failure.newly_failed():
            self._fail(i, st)
        if self.refine:  # an isolated sensor's tau is a bias state (while the GLR, which runs
            # beside PAM, has a bias there too) ...
            if dec.accept_glr >= 0:  # ... until the GLR sees that sensor change again: its
                i = dec.accept_glr  # tau random-walks for a while, or -- the GLR's bias gone
                self._pam_free[i] = self.config.supervisor.holdoff_ticks  # -- starts again at 0
                if (dec.sensor_faulty[i]
                        and abs(self.mu_acc[i]) < self.config.supervisor.bias_floor):
                    self.pam.reset_tau(self._one_hot(i))
            np.greater(self._pam_free, 0, out=self._pam_moving)  # random-walks for a while
            self._pam_free -= self._pam_moving
            glr_biased = np.abs(self.mu_acc) >= self.config.supervisor.bias_floor
            self.pam.hold_bias(dec.sensor_faulty & ~self.failure.failed & ~self._pam_moving
                               & glr_biased)
        if self._retrack_left > 0:  # (only there is a step of it looked at: below)
            np.copyto(self._bias_was, self._bias_sel)
        if self.config.sensor_fd == "glr":
            self._bias_sel[:] = self.mu_ref
        else:
            np.multiply(self.pam.tau_hat, dec.sensor_faulty, out=self._bias_sel)
        # a bias found or cleared as a hold-off ends was there (or gone) through it: the
        # estimators' states took it in for seconds, which the GLR's correction over its window
        # of L ticks does not undo (its onset is older than the window), and the compensation's
        # step moved their predictions at once (the T4 completion by 9 degC in one tick): any
        # step of the compensation then sets them from the corrected measurement again at the
        # next step, before they see it (seed 102 of the generated `mixed` profile: a P2 bias
        # found at the end of a 3.8 s hold-off, the filter's residual named T4 0.06 s later)
        if self._retrack_left > 0:
            np.greater_equal(np.abs(self._bias_sel - self._bias_was),
                             self.config.supervisor.bias_floor, out=self._rebase_mask)
            self._rebase_pending = bool(self._rebase_mask.any())
        # -- reconstruction (Eq. 57 / 64) and control
        np.multiply(self._bias_sel, y0, out=st.y_corrected)
        np.subtract(y, st.y_corrected, out=st.y_corrected)
        if np.count_nonzero(self._unused):  # analytical redundancy: the model's estimate stands in
            st.y_corrected[self._unused] = self._y_pred[self._unused]
        ftc = self.config.ftc
        # the paper's PI baseline integrates the raw RPM; "pi-rec" is PI on the reconstruction
        reconstructs = ftc and self.config.controller != "pi"
        rpm_fb = float(st.y_corrected[0]) if reconstructs else float(y[0])
        if self._unused[0]:  # a failed or dropped RPM: the model's estimate in any case
            rpm_fb = float(st.y_corrected[0])
        beta_now = self._beta_confirmed(dec)
        bounds = None
        if self.protection is not None:  # min-max selection: the limit loops' bounds
            rpm_est = float(sched.x0[0] + self.actuator_fd.x_hat[0])
            bounds = self.protection.bounds(rpm_est, float(st.y_corrected[4]), u_prev,
                                            1.0 - beta_now, self._healthy())
        # reconfiguration (Eq. 29, 34): beta_hat only once the supervisor confirmed it
        beta_c = beta_now if ftc else 0.0
        # the loss in use moves when the hold-off lets the held one go (a loss that ramped on
        # through the gap: 0.10 -> 0.20, the command 82 -> 94 g/s at once and 570 rpm over the
        # reference, generated seed 2011): the integrator is solved for the applied fuel again
        if (released and self._beta_hold is not None
                and abs(beta_now - self._beta_hold) > RELEASE_RETRACK_BETA):
            self._retrack_now = True
        if (self._resync_now or self._retrack_now or self._rebase_now
                or (not self._commanded and self._k > 0)):
            # bumpless: after a gap, and while the valve applies the plant's own fuel (hold,
            # fail-safe), the speed loop's integrator tracks the fuel applied (not at the
            # first step: nothing has been integrated yet, the controller starts at the trim
            # point, and the plant's first sample is always its own HOLD of the trim fuel --
            # a lockstep rig equals the offline simulator)
            self._track_applied(rpm_fb, float(st.rpm_ref), beta_c)
        if self._smc is None:
            u = self._pi.update(st.rpm_ref, rpm_fb, bounds)
            demand = self._pi.demand
        else:
            e_r = self._smc.e_r
            u = self._smc.update(self._smc_state(), rpm_fb, st.rpm_ref, beta_c, bounds)
            if self._valve_failed:  # the command does not reach the engine: no integration
                self._smc.e_r, self._smc.integrating = e_r, False
            demand = self._smc.demand
            st.s, st.u_l, st.u_n = self._smc.s, self._smc.u_l, self._smc.u_n
            st.e_r = self._smc.e_r
            st.beta_used = self._smc.beta_hat
        u = self._limit(u)
        if not np.isfinite(u):  # never let a non-finite command leave the core
            u = u_prev
        if self.protection is not None:
            st.limiter = int(self.protection.judge(demand, u))
            self._authority(st, 1.0 - beta_now, rpm_est)
        self._fill_status(st, dec, u)
        if self.valve is not None:
            self.valve.command(u)
        self._u_prev = u
        self._k += 1
        return u, st

    def resync(self) -> None:
        """Re-synchronise with the engine at the next :meth:`step`: after a gap in the samples
        (a stalled or restarted ECU process, a bus that held them up) every estimate is of the
        engine as it was. At that step the fuel histories restart at the fuel applied; each
        estimator's state is set from the measurement -- the measured states from the
        samples used (corrected for the biases that estimator carries), the unmeasured ones at
        their steady state given those and the fuel, x_u = (I - Phi_uu)^-1 (Phi_um x_m +
        Gamma_u du) -- with its initial covariance (the loss beta, the sensor biases and the
        component health keep theirs); the GLR forgets its onsets; the rate and reading checks
        take no difference across the gap; no fault is newly decided, counted or cleared for
        ``supervisor.resync_settle_s`` plus three time constants of the slowest known sensor
        lag (over the envelope counted only at a steady speed, at most
        ``supervisor.resync_max_s``; the decisions made before stand) and no bias fails a
        sensor meanwhile; the speed loop restarts bumpless from the fuel applied. The process
        shell calls it (docs/fd.md "Re-synchronisation"); one run's core only."""
        if not self._own_estimators:
            raise ValueError("resync is a core's with its own estimators (not a batch row)")
        self._resync_pending = True

    @property
    def settling(self) -> bool:
        """A re-synchronisation's hold-off is on (:meth:`resync`): no fault newly decided."""
        return self._resync_hold > 0 and self._resync_cap > 0

    def _resync_inputs(self, u_applied: float | None) -> None:
        """Phase 0 of a re-synchronising step: the fuel systems' histories at the fuel the
        valve applied over the last interval, the lag completion from a steady start, the
        rate and reading checks without a last sample."""
        u = self._u_prev if u_applied is None or not np.isfinite(u_applied) else float(u_applied)
        if not self.settling:  # (a gap within a hold-off keeps the loss held before the first)
            self._beta_hold = None
            self._beta_hold = self._beta_confirmed(self.supervisor.out)
        self.fuel_system.reset(u)
        self._fuel_eff.reset((1.0 - self._beta_confirmed(self.supervisor.out)) * u)
        if self._lag_state:
            self.actuator_fd.resync_fuel(u)
        self._s_started = False
        self.failure.restart_rate()
        if self.reading is not None:
            self.reading.restart()
        hc = self.config.health
        self._settle = max(self._settle, round(hc.settle_s / self.model.ts))
        sv = self.config.supervisor
        _, _, t4_lag, p_lag = self.config.dynamics.values()  # a lagging reading catches up
        self._resync_hold = round((sv.resync_settle_s + 3.0 * max(t4_lag, p_lag))
                                  / self.model.ts)  # (95 % in three time constants)
        self._resync_cap = round(sv.resync_max_s / self.model.ts)

    def _restart_refinement(self, fold: bool) -> None:
        """Each refining sensor's refinement starts again (``fold``: its refined bias becomes
        the accepted one first). The refinement's signature is the filter's response to the
        bias since its acceptance, which a state set anew from the measurement (a resync, a
        rebase) no longer carries, and a filter re-converging through a hold-off is no
        evidence about a bias: continued across a resync, the least squares took the recovery
        for the bias (seed 102: a -2.15 % P2 bias refined to -4.5 % through a 5 s hold-off;
        restarted at the resync but run through it, to -7.4 %). So a resync folds what was
        refined before the gap, and the refinement restarts every tick of the hold-off and of
        the ``RETRACK_AFTER_S`` after it, where the compensation moves by the GLR's decisions
        only (restarted at the hold-off's end, its first one-tick estimates of a filter still
        re-converging stepped the compensation by 0.2 % and more: seed 2011 named T4)."""
        if not self.refine or not self.glr.refining.any():
            return
        if fold:
            self.mu_acc += self.glr.residual(self._delta)
        for i in np.flatnonzero(self.glr.refining):
            self.glr.start_refinement(int(i))
        self.mu_ref[:] = self.mu_acc

    def _resync_state(self, y_dev: NDArray[np.float64], du: float) -> NDArray[np.float64]:
        """The state deviation (n,) in this tick's frame that the samples used, ``y_dev``
        (deviation, corrected for an estimator's biases), and the fuel deviation ``du`` make
        of the engine: measured states y_i - D_i du, the rest at their steady state given
        those (a sample not used counts as not measured)."""
        sched, model = self.schedule, self.model
        phi, gamma, d = ((sched.Phi, sched.Gamma, sched.D) if sched.scheduled
                         else (model.Phi, model.Gamma[:, 0], model.D[:, 0]))
        used = ~self._unused & np.isfinite(y_dev)
        m = self._sel[used]
        rest = np.setdiff1d(np.arange(model.n), m)
        x = np.zeros(model.n)
        x[m] = y_dev[used] - d[used] * du
        if rest.size:
            a = np.eye(rest.size) - phi[np.ix_(rest, rest)]
            x[rest] = np.linalg.solve(a, phi[np.ix_(rest, m)] @ x[m] + gamma[rest] * du)
        return x

    def _resync_estimators(self) -> None:
        """Phase 1b of a re-synchronising step (after :meth:`prepare`, before the
        estimators' steps): each estimator's state from this tick's measurement, in the frame
        its step moves from (``dx0``: the frame's shift this tick)."""
        self.status.events.append(("resync", "estimators"))
        sched = self.schedule
        dx0 = sched.dx0 if sched.scheduled else 0.0
        dy0 = sched.dy0 if sched.scheduled else 0.0
        du = self._du_eff
        self.actuator_fd.resync(self._resync_state(self._y_fd, du) - dx0)
        self.rkf.resync(self._resync_state(self._y_glr, du) - dx0)
        self.glr.restart()
        tau = self.pam.tau_hat * self._y0
        xf = np.where(np.isfinite(self._y_dev), self._y_dev, 0.0)
        self.pam.resync(self._resync_state(self._y_dev - tau, du) - dx0, xf - dy0, du)
        # this tick's lag completion ran on the old estimate (as a steady start: nothing held
        # back); the next one starts steady again, from the re-synchronised prediction
        self._s_started = False

    def _rebase_estimators(self) -> None:
        """Phase 1b of a step after a step of the compensation just after a hold-off
        (``_rebase_pending``, docs/fd.md "A step of the compensation as the hold-off ends"):
        the states the changed sensors measure, in each estimator, from this tick's corrected
        measurement (as :meth:`_resync_estimators` sets them); every other state, the
        covariances and the lag completion as they are -- set wholly from the measurement, an
        on-board model a few degrees off the engine relaxed T4 by 7 degC within 3 ticks and
        named it; the completion restarted put back what the lag held (18 degC)."""
        self.status.events.append(("rebase", "estimators"))
        dx0 = self.schedule.dx0 if self.schedule.scheduled else 0.0
        du = self._du_eff
        m = self._sel[self._rebase_mask]
        tau = self.pam.tau_hat * self._y0
        for y_dev, x in ((self._y_fd, self.actuator_fd.x_hat), (self._y_glr, self.rkf.x),
                         (self._y_dev - tau, self.pam.z[:self.model.n])):
            x[m] = (self._resync_state(y_dev, du) - dx0)[m]
        self.glr.restart()
        # the next prediction moves with the re-based states (and the filters' reaction to
        # them, which is the rebase's too: it comes only after a hold-off), the engine does not
        # -- measured, only the states' own effect left T4 named on seed 102's 3 s stall
        self._s_rebase = True

    def _rearm_beta(self) -> None:
        """Re-arm beta_hat at its baseline (``ActuatorFD.reset_beta``) and move a lag
        completion's lagged image by the re-arm's own effect on the prediction: the
        prediction jumps with the estimate, the engine does not, so what the lag holds back
        stays what it held. Only the re-arm's own effect: the whole next-tick
        change of the prediction also carries the filter's reaction to a bias it has not
        compensated yet, which it undoes within 0.1 s -- moved by it, the completion swung to
        -9 and -20 degC on ordinary runs and named T4 (generated seeds 304, 422, attack
        review). Before: a beta_hat gone to -5.6 % through a hold-off, re-armed at a clear,
        dropped the completed T4 by 7 degC and named it (seed 102)."""
        lagged = self._lagged.size and self._s_started
        if lagged:
            self.actuator_fd.predict_outputs(self._u_in, self._y_moved[0])
        self.actuator_fd.reset_beta()
        if lagged:
            self.actuator_fd.predict_outputs(self._u_in, self._y_moved[1])
            lag = self._lagged
            self._s_pred[lag] += self._y_moved[1, lag] - self._y_moved[0, lag]

    def _track_applied(self, rpm_fb: float, rpm_ref: float, beta: float) -> None:
        """The speed loop bumpless at the fuel the valve applied: its next command, with this
        tick's state, error and the loss it is reconfigured with (``beta``), is that fuel
        (SMC: e_r solved for it; PI: the integral less the proportional part, its slew
        window at the applied fuel)."""
        if self._smc is not None:
            self._smc.reset(self._u_prev, x_hat=self._smc_state().copy(), rpm_ref=rpm_ref,
                            beta_hat=beta)
        else:
            self._pi.reset(self._u_prev - self._pi.kp * (rpm_ref - rpm_fb))
            self._pi.last_u = self._u_prev

    def _smc_state(self) -> NDArray[np.float64]:
        """The SMC's state: the estimate as a deviation from the SMC's own design point (over
        the envelope the estimate is the scheduled frame's; a view of ``_x_smc`` then)."""
        x = self.actuator_fd.x_hat
        if not self.schedule.scheduled:
            return x
        np.add(x, self.schedule.x0, out=self._x_smc)
        self._x_smc -= self.smc_model.x0
        return self._x_smc

    def _begin_tick(self, t: float, u_applied: float | None) -> EcuStatus:
        """The tick's status record, cleared of last tick's events, and the applied fuel."""
        st = self.status
        st.events.clear()
        st.k, st.t = self._k, t
        if self._t_start is None:  # the health baseline is learned from the core's start
            self._t_start = t  # (a restarted ECU joins a running engine: t >> learn_s)
        self._t_age = t - self._t_start
        st.rpm_ref = self.reference.at(t)
        if u_applied is not None and np.isfinite(u_applied):
            self._u_prev = float(u_applied)
        return st

    def _flameout_blind(self) -> bool:
        """The fault diagnosis distrusts a sensor the flameout check reads (failed, isolated,
        or named stuck or noisy by the reading checks, as of the last tick)."""
        i = FlameoutMonitor.READS
        bad = self.failure.failed[i].any() or self.supervisor.out.sensor_faulty[i].any()
        return bool(bad or (self.reading is not None and self.reading.faulty[i].any()))

    def _resume_after_flameout(self, t: float) -> None:
        """Leave a FLAMEOUT the engine refuted: the speed loop restarts bumpless from the fuel
        now applied (the estimators pick up from their last state)."""
        self.status.events.append(("flameout_refuted", "burner"))
        if self._smc is not None:
            self._smc.reset(self._u_prev, x_hat=self._smc_state().copy(),
                            rpm_ref=self.reference.at(t))
        else:
            self._pi.reset(self._u_prev)

    def _flamed_out(self, y: NDArray[np.float64], t: float,
                    u_applied: float | None) -> tuple[float, EcuStatus]:
        """The combustor is out (:mod:`ecu.fd.flameout`, latched: no relight): the fuel goes
        to the metering minimum at the slew limit -- no fuel into an unlit combustor beyond
        what the valve cannot shut -- the estimators and the fault diagnosis stop (their model
        is of a burning engine: every residual now is the flameout's, none a fault's), and the
        status says FLAMEOUT, nothing isolated."""
        st = self._begin_tick(t, u_applied)
        if st.mode != Mode.FLAMEOUT:
            st.events.append(("flameout", "burner"))
        u = self._limit(self.model.fuel.min)
        st.fuel_cmd = u
        st.mode = Mode.FLAMEOUT
        st.isolated = Isolated.NONE
        st.act_detected = st.sens_detected = st.saturated = False
        st.sensor_hold = False
        # nothing estimated stands: no reconstruction, no biases, no loss, no speed to hold
        st.y_corrected[:] = y
        st.bias_glr[:] = 0.0
        st.bias_pam[:] = 0.0
        st.beta_hat = st.beta_used = 0.0
        st.achievable_rpm = 0.0
        if self.protection is not None:
            st.limiter = int(Limiter.METERING_MIN)
        if self.valve is not None:
            self.valve.command(u)
        self._u_prev = u
        self._k += 1
        return u, st

    def _track_rate(self) -> None:
        """The estimated speed's rate, low-passed over 0.2 s (one tick's difference is noise,
        ~3000 rpm/s): what tells a held speed from a transient (envelope)."""
        rpm = self.schedule.rho  # the speed estimated last tick (this tick's frame)
        self._rpm_rate += 0.05 * ((rpm - self._rpm_est_prev) / self.model.ts - self._rpm_rate)
        self._rpm_est_prev = rpm

    def _health_policy(self, t: float) -> None:
        """Whether and how fast the actuator filter may learn component health this tick: at
        a held speed with nothing abrupt under way -- no actuator fault or hold, no sensor
        hypothesis of the GLR above its threshold (a bias the supervisor has not accepted
        yet), the speed changing slower than ``steady_rate_rpm_s``, and ``settle_s`` after any
        of these (docs/fd.md "Component health"). While the baseline is learned (no decisions
        yet) the GLR's hypotheses are the unlearned wear itself: only a fast change (or a
        sensor not used) pauses."""
        hc = self.config.health
        dec = self.supervisor.out
        fast = abs(self._rpm_rate) > hc.steady_rate_rpm_s
        sensor_news = float(self.glr.ratio[1:].max()) > self.thresholds["glr"]
        # a failed or unused sensor leaves the health states without the measurement they
        # were identified from: they hold
        abrupt = fast or bool(np.count_nonzero(self._unused)) or (not self.health.learning and (
            dec.act_detected or dec.act_transient or sensor_news))
        if abrupt:
            self._settle = round(hc.settle_s / self.model.ts)
        elif self._settle > 0:
            self._settle -= 1
        q, frozen = self.components.policy(t, self._settle > 0)
        self.actuator_fd.q_health, self.actuator_fd.health_frozen = q, frozen

    def _health_judge(self, t: float) -> None:
        """Bound the estimate, and annunciate a degraded engine on its rising edge."""
        h = self.actuator_fd.h_hat
        np.clip(h, -self.config.health.components_limit, self.config.health.components_limit,
                out=h)
        was = self.components.degraded
        if self.components.judge(h, t) and not was:
            i = int(np.argmax(np.abs(h)))
            self.status.events.append(("degraded", self.components.params[i]))

    def _one_hot(self, i: int) -> NDArray[np.bool_]:
        mask = np.zeros(self.model.p, dtype=bool)
        mask[i] = True
        return mask

    def _bias_fail_allowed(self, dec) -> NDArray[np.bool_]:
        """The sensors a bias estimate beyond the plausible may fail this tick: none while an
        actuator fault is detected or its transient holds the sensor decisions (the deviation
        is the actuator's; envelope -- ``bias_fail_in_actuator_fault``), none once
        ``max_failed`` sensors have failed (analytical redundancy
        never replaces every sensor), and the RPM sensor -- the controlled variable's own --
        only where ``rpm_bias_fail`` allows (implausible samples fail any sensor)."""
        ok = self._fail_ok
        sv = self.config.supervisor
        ok[:] = sv.bias_fail_in_actuator_fault or not (dec.act_detected or dec.act_transient)
        if np.count_nonzero(self.failure.failed) >= sv.max_failed:
            ok[:] = False
        if not sv.rpm_bias_fail:
            ok[0] = False
        return ok

    def _authority(self, st: EcuStatus, effectiveness: float, rpm_est: float) -> None:
        """SATURATED: the reference is beyond the speed the fuel can hold (the metering limit
        and the accommodation cap at the effectiveness in use, the top of the steady envelope,
        the overspeed limit); ``achievable_rpm`` is that speed (:meth:`Protection.achievable`).
        A limit loop that holds the command (accel, overspeed, T4, cap: in at least 20 % of the
        last 50 ticks) while the speed stands (estimated rate below ``health.steady_rate_rpm_s``)
        short of the reference also bounds it, at the speed it holds: the protection's tables
        are the healthy engine's, and a worn one reaches its EGT limit sooner (27 850 rpm for
        3 % wear where the table says 29 690). Not while the valve has failed: then the valve,
        not a limit, keeps the speed short (ACTUATOR_DETECTED)."""
        achievable = self.protection.achievable(effectiveness, self._healthy_max, rpm_est)
        holding = st.limiter in _UPPER_LOOPS
        self._held_n += int(holding) - int(self._held_ring[self._held_i])
        self._held_ring[self._held_i] = holding
        self._held_i = (self._held_i + 1) % self._held_ring.size
        margin = self.config.protection.saturated_margin_rpm
        if (self._held_n >= 0.2 * self._held_ring.size and not self._valve_failed
                and abs(self._rpm_rate) < self.config.health.steady_rate_rpm_s
                and rpm_est < st.rpm_ref - margin):
            achievable = min(achievable, rpm_est)
        st.achievable_rpm = achievable
        short = st.rpm_ref > st.achievable_rpm + margin
        # debounced both ways: saturated_ticks short to set it, as many not short to clear it
        # (a speed held near ref - margin by a limit loop flickered tick by tick)
        n = self.config.protection.saturated_ticks
        self._short = min(self._short + 1, n) if short else max(self._short - 1, 0)
        if self._short >= n:
            st.saturated = True
        elif self._short == 0:
            st.saturated = False

    def _healthy(self) -> float:
        """The effectiveness were a loss to vanish now (the accommodation cap's ``healthy``,
        :meth:`ecu.protection.Protection.cap`), updated once a tick: the largest 1 - beta_b
        the learned baseline has shown since its learning ended (envelope: a fuel path that
        gives more than the design's, b-scale 1.1, is learned as beta_b -0.1), never below 1.
        Never lower than before, because a baseline that says less reaches the burner may be a
        loss that came on slowly (it learns up to 30 % without an alarm), which can clear as
        any other -- and one learned on top of a b-scale-1.1 path would otherwise wipe out the
        only evidence of it (a review: cleared at 994 degC)."""
        if self.health is not None and not self.health.learning:
            self._healthy_max = max(self._healthy_max, 1.0 - self.health.beta_b)
        return self._healthy_max

    def _beta_confirmed(self, dec) -> float:
        """beta_hat once the supervisor confirmed the actuator fault, else 0 (envelope: the
        learned baseline); bounded to [0, smc.beta_max] (envelope: [health.beta_min,
        smc.beta_max]) for the estimators and the controller alike. During a
        re-synchronisation's hold-off the loss in use before the gap (:meth:`resync`): the
        estimate re-converges from the measurement then -- from a point below idle it ran to
        beta_hat 9 within 0.1 s, the accommodation opened the valve to its limit and the
        engine blew out."""
        if self._beta_hold is not None and (self._resync_pending or self.settling):
            return self._beta_hold
        if self.health is None:
            if not dec.act_detected:
                return 0.0
            return min(max(self.actuator_fd.beta_hat, 0.0), self.config.smc.beta_max)
        if not dec.act_detected:
            return self.health.beta_b
        return min(max(self.actuator_fd.beta_hat, self.config.health.beta_min),
                   self.config.smc.beta_max)

    def _health_cov(self) -> None:
        """The robust KF's model uncertainty off the operating line: health learned in steady
        running is known to sigma_h (``glr.health_uncertainty``) in the directions steady data
        cannot tell apart, and off the line those directions show. With dH_y the outputs' rows
        of the prediction's health Jacobian at last tick's speed estimate and the effective fuel
        less the same on the operating line of the worn engine at that speed
        (:meth:`DesignSchedule.health_off_line`; the rotor's row times Ts):
        M = sigma_h^2 dH_y dH_y^T (0 in steady running)."""
        sc = self.schedule
        hy = self._hy
        # the prediction's point: the speed estimated last tick (this tick's frame, from which
        # the robust KF predicts) and the effective fuel it predicts with
        np.take(sc.health_off_line(sc.rho, self._du_eff + sc.u0, self._h_off), sc.sel, axis=0,
                out=hy)
        hy[0] *= sc.ts
        np.matmul(hy, hy.T, out=self.rkf.model_cov)
        self.rkf.model_cov *= self._consider**2

    def _complete_lags(self, y: NDArray[np.float64], u_in: float,
                       t: float) -> NDArray[np.float64]:
        """A lagging sensor's reading plus what its lag still holds back, by the model: the
        prediction y_hat of this tick (before the update) and its lagged image s_hat (the same
        first-order lag, s_hat[k] = a s_hat[k-1] + (1 - a) y_hat[k]) give
        y_c = y + (y_hat - s_hat) on the lagging channels. A bias (added after the lag) passes
        unchanged; the engine's transients come through as fast as the model's prediction.
        While the baseline is learned (envelope, the first ``health.learn_s``) nothing is
        completed: the model is converging, the engine starts steady."""
        yh = self.actuator_fd.predict_outputs(u_in, self._y_hat)
        yh += self._y_frame
        lag, a = self._lagged, self._lag_a[self._lagged]
        self._completing = self._s_started and not (
            self.health is not None and t < self.config.health.learn_s)
        if not self._completing:
            # from a steady start, and while the baseline is learned: the model converging on
            # the engine (a worn one runs T4 tens of degrees off the design) is no transient of
            # the engine the lag would hold back
            self._s_pred[lag] = yh[lag]
            self._s_started = True
        elif self._s_rebase:  # re-based: the lag holds back what it held (_rebase_estimators)
            self._s_pred[lag] = yh[lag] - self._held[lag]
        else:
            self._s_pred[lag] = a * self._s_pred[lag] + (1.0 - a) * yh[lag]
        self._s_rebase = False
        out = self._y_lag
        out[:] = y
        held = yh[lag] - self._s_pred[lag]
        self._held[lag] = held
        out[lag] += held
        # through a resync's hold-off the model is far from its envelope (a recovery from
        # fail-safe idle) and the lag keeps the memory of its errors: as the hold-off ends, what
        # the completion adds then is trusted not at all (kappa 1 once: held at that peak and
        # decaying with the lag) -- on generated seed 103 (a 0.96 s thermocouple, a 3 s stall
        # from 23.8 krpm to 7.2) it still added 17 degC for 5 of the lag's as the 5 s hold-off
        # ended, and T4 was named. (Through the whole hold-off, it cost the estimators T4's
        # information: seed 111's loss found at the hold-off's end, then T2 and P2 named.)
        kappa = 1.0 if self._completion_released else self._kappa
        self._completion_released = False
        if self._own_estimators and (kappa > 0.0 or self._slow_var.any()):
            # the completion is the model's: trust it to kappa of what it adds, held at its
            # peak and decaying with the lag (what it adds crosses zero in a transient, the
            # lag's memory of the model's error does not), plus a slow lag's coloured
            # residual (the actuator filter and the robust KF share this R; the GLR
            # normalises with it)
            r = self.actuator_fd._r
            v = self._held_var
            np.maximum((kappa * held) ** 2, self._lag_a2 * v, out=v)
            self._r_base[lag] = self._r_fixed + v
            r[lag, lag] = self._r_base[lag]
            self.rkf.set_r_diagonal(lag, r[lag, lag])
        return out

    def _reading_events(self, st: EcuStatus) -> None:
        """Events of the reading checks: a sensor stuck or noisy (each kind when it starts),
        and its reading fine again."""
        rd = self.reading
        was = self._reading_was  # (2, p): stuck, noisy
        if np.array_equal(rd.stuck, was[0]) and np.array_equal(rd.noisy, was[1]):
            return
        for i in range(rd.p):
            if rd.stuck[i] and not was[0, i]:
                st.events.append(("sensor_stuck", SENSORS[i]))
            if rd.noisy[i] and not was[1, i]:
                st.events.append(("sensor_noisy", SENSORS[i]))
            if not rd.faulty[i] and (was[0, i] or was[1, i]):
                st.events.append(("reading_ok", SENSORS[i]))
        was[0], was[1] = rd.stuck, rd.noisy

    def _scale_r(self) -> None:
        """A noisy sensor's R in the actuator filter and the robust KF (which share it; the
        GLR normalises with it): its base times the reading's variance ratio, back to the base
        once it is quiet (PAM's x_f noise is left as designed: docs/fd.md)."""
        scale = self.reading.scale
        idx = np.flatnonzero(self.reading.noisy | self._r_scaled)
        if not idx.size:
            return
        r = self.actuator_fd._r
        r[idx, idx] = self._r_base[idx] * scale[idx]
        self.rkf.set_r_diagonal(idx, r[idx, idx])
        np.copyto(self._r_scaled, self.reading.noisy)

    def _substitute(self, y: NDArray[np.float64], unused: NDArray[np.bool_],
                    u_prev: float) -> NDArray[np.float64]:
        """``y`` with the unused samples replaced by the predicted outputs plus the bias in
        use (so that after compensation the estimators see the prediction: no innovation)."""
        if not np.count_nonzero(unused):
            return y
        self.actuator_fd.predict_outputs(u_prev, self._y_pred)
        self._y_pred += self._y_frame
        y_use = self._y_use
        y_use[:] = y
        y_use[unused] = self._y_pred[unused] + self._bias_sel[unused] * self._y0[unused]
        return y_use

    def _fail(self, i: int, st: EcuStatus) -> None:
        """Sensor i has failed: its bias estimates go (its value is the model's from now on)."""
        self.mu_acc[i] = 0.0
        self.mu_ref[i] = 0.0
        self.glr.stop_refinement(i)
        mask = np.zeros(self.model.p, dtype=bool)
        mask[i] = True
        self.pam.reset_tau(mask)
        self._bias_sel[i] = 0.0
        self._unused[i] = True
        self.actuator_fd.predict_outputs(self._u_in, self._y_pred)
        self._y_pred += self._y_frame
        st.events.append(("sensor_failed", SENSORS[i]))

    def _compensate_actuator_filter(self, i: int, mu_act: float) -> None:
        """Correct the actuator filter (and a lag completion's image) for a bias of sensor i
        it saw unseen, ``mu_act``, by its own Willsky-Jones signature (docs/fd.md item 7)."""
        age = int(self.glr.age[self.glr.best_slot[i + 1]])
        if age > self.glr.L:
            return
        # the actuator filter took the bias in since its onset too, with its own gains: the
        # same correction by its own signature -- else its prediction swings back over the
        # next ticks, no engine transient (seed 1035: a +2.8 % RPM bias, the completed T4
        # 26 degC low for two ticks, a -3.7 % T4 "bias" accepted and named for 23 s). Not
        # just after a hold-off: a change found then is older than the window, and the
        # rebase that follows sets the states from the measurement (_rebase_estimators;
        # corrected twice, seed 102's 3 s stall named T4). Only for an onset inside the
        # window: at its oldest slot the change may be older (a drift's increments, a
        # mismatch, accepted there every time), its signature truncated, and a correction
        # by it a guess
        f = self._f_unit
        f.fill(0.0)
        f[i] = self._y0[i]
        completing = self._lagged.size and self._completing
        fd = self.actuator_fd
        fd.z -= mu_act * fd.bias_signature(f, age, self._lag_a if completing else None)
        if completing:
            # and the completion's image by what the bias did to it: the lags hold back
            # what they held (attack review, seed 3041: a T4 clear's correction stepped the
            # completed T4 by 2 degC and the refinement named it)
            self._s_pred[self._lagged] -= mu_act * fd.lag_signature[self._lagged]

    def _accept_glr(self, i: int) -> None:
        """Compensation after a confirmed GLR detection on sensor i (docs/fd.md)."""
        mu = float(self.glr.mu[i + 1])
        # the actuator filter is fed the refined estimate: what it saw unseen is mu less the
        # refinement of sensor i in use (a change of a refined bias)
        mu_act = mu - (self.mu_ref[i] - self.mu_acc[i])
        self.mu_acc[i] += mu
        self.rkf.x -= mu * self.glr.state_signature(i + 1)
        if self._compensate_act and self._retrack_left == 0:  # (a batch's rows: never)
            self._compensate_actuator_filter(i, mu_act)
        self.glr.restart()
        if self.refine:
            # refined while it could be named: at the floor, or -- a sensor named now -- down
            # to the supervisor's hysteresis level (a clear accepted at 0.11 % of a 2.15 % bias
            # stopped refining below the floor and named P2 for the rest of the run: seed 102)
            sv = self.supervisor
            level = sv.bias_floor * (sv.floor_hysteresis if sv.out.sensor_faulty[i] else 1.0)
            if abs(self.mu_acc[i]) >= level:
                self.glr.start_refinement(i)
            else:
                self.glr.stop_refinement(i)
        if not self.supervisor.out.act_detected:
            self._rearm_beta()

    def _fill_status(self, st: EcuStatus, dec, u: float) -> None:
        st.fuel_cmd = u
        st.act_detected = dec.act_detected or self._valve_failed
        reading = (self.reading.faulty if self.reading is not None
                   and np.count_nonzero(self.reading.faulty) else None)
        st.sens_detected = bool(np.count_nonzero(dec.sensor_faulty)) or reading is not None
        if dec.isolated_sensor >= 0:  # the supervisor's (its compensation is in force) ...
            st.isolated = Isolated(dec.isolated_sensor + 2)
        elif reading is not None:  # ... else the reading's own evidence
            st.isolated = Isolated(int(np.flatnonzero(reading)[0]) + 2)
        elif st.act_detected:
            st.isolated = Isolated.ACTUATOR
        else:
            st.isolated = Isolated.NONE
        st.beta_hat = self.actuator_fd.beta_hat
        if self.health is not None:  # the loss relative to the learned baseline
            st.beta_hat = self.health.relative(st.beta_hat)
            st.health_beta = self.health.beta_b
            st.learning = self.health.learning
        if self.components is not None:
            st.health[:] = self.actuator_fd.h_hat
            st.health_valid = True
            st.degraded = self.components.degraded
        st.sensor_hold = dec.act_transient
        st.sensor_failed[:] = self.failure.failed
        st.d_beta = self.actuator_fd.d_beta
        st.bias_glr[:] = self.mu_ref
        st.stat_glr[:] = self.glr.ratio[1:]
        st.bias_pam[:] = self.pam.tau_hat
        st.innov_stat = self.glr.e_stat
        st.innov_alarm = self.glr.e_stat > self.thresholds["innovation"]
        st.stat_pam[:] = self.pam.d_tau
        ftc = self.config.ftc
        act = dec.act_detected and ftc
        sens = st.sens_detected and ftc
        # honest modes: accommodation only where the controller does it (the SMC with FTC and a
        # loss it divides by), reconstruction only where the controller is fed it
        accommodating = act and self._smc is not None and st.beta_used > 0.0
        if st.act_detected and not accommodating:  # a failed valve is never accommodated
            act = False
            detected_only = True
        else:
            detected_only = False
        if self.config.controller == "pi":
            sens = False
        st.mode = (
            Mode.SENSOR_FAILED if np.count_nonzero(self.failure.failed)
            else Mode.SATURATED if st.saturated
            else Mode.ACTUATOR_AND_SENSOR if act and sens
            else Mode.ACTUATOR_ACCOMMODATED if act
            else Mode.SENSOR_RECONSTRUCTED if sens
            else Mode.ACTUATOR_DETECTED if detected_only
            else Mode.NOMINAL
        )
        st.events.extend(dec.events)
