"""Issue 4 acceptance: SMC-FTC against PI and against SMC without FTC, in the full closed loop
(plant core, FD, supervisor, controller), on the paper's and on other scenarios."""

import numpy as np
import pytest
from fdutil import make_scenario, run

ACTUATOR_CASES = [
    "paper-actuator",
    make_scenario([("actuator", 4.3, 0.3), ("actuator", 9.77, 0.45)], duration=15.0, seed=4,
                  name="act-a"),
    make_scenario([("actuator", 5.0, 0.15)], ref=[[0.0, 27000.0], [2.0, 27600.0]],
                  duration=10.0, seed=7, name="act-b"),
    make_scenario([("actuator", 3.5, 0.4), ("actuator", 8.0, 0.0)],
                  ref=[[0.0, 27000.0], [6.0, 26500.0]], duration=12.0, seed=9, name="act-c"),
]


@pytest.fixture(scope="module", params=range(len(ACTUATOR_CASES)))
def actuator_runs(request):
    """The paper's comparison, as the paper makes it: without the FADEC's limit loops. With
    them (on in every design) the paper's PI overshoots into the overspeed regulator when the
    loss of paper-actuator shrinks (31 265 rpm unprotected, held at 29 748) and the limiter,
    not the PI, sets its peak; the SMC-FTC touches no limiter (tests/test_protection.py)."""
    sc = ACTUATOR_CASES[request.param]
    return {c: run(sc, controller=c, protection={"enabled": False})[1] for c in ("pi", "smc")}


def test_smc_ftc_halves_the_peak_and_settles_sooner(actuator_runs):
    pi = actuator_runs["pi"]["tracking"]["actuator_faults"]
    smc = actuator_runs["smc"]["tracking"]["actuator_faults"]
    assert len(pi) == len(smc) > 0
    for p, s in zip(pi, smc):
        assert s["peak_abs_error_rpm"] <= 0.5 * p["peak_abs_error_rpm"], (p, s)
        assert s["settling_time_s"] is not None
        assert p["settling_time_s"] is None or s["settling_time_s"] < p["settling_time_s"]
    assert actuator_runs["smc"]["false_alarms"] == 0


def test_without_ftc_the_smc_is_worse_than_with_it():
    _, on = run("paper-actuator")
    _, off = run("paper-actuator", ftc=False)
    for a, b in zip(on["tracking"]["actuator_faults"], off["tracking"]["actuator_faults"]):
        assert b["peak_abs_error_rpm"] > 1.5 * a["peak_abs_error_rpm"]
    assert off["controller"] == "smc" and off["ftc"] is False


RPM_CASES = [
    "paper-sensor-RPM",
    make_scenario([("RPM", 4.0, -0.03), ("RPM", 10.0, 0.015)],
                  ref=[[0.0, 27000.0], [2.0, 27500.0]], duration=16.0, seed=3, name="rpm-a"),
]


def _offsets(cols, faults, settle=1.0, last=None):
    """Mean true-RPM offset from the reference per bias entry, once the estimate settled
    (``last``: only over the last ``last`` seconds before the next change)."""
    t, e = cols["t"], cols["rpm_true"] - cols["rpm_ref"]
    ends = [f.onset_s for f in faults[1:]] + [t[-1] + 0.01]
    out = []
    for f, end in zip(faults, ends):
        start = f.onset_s + settle if last is None else end - last
        w = (t >= start) & (t < end)
        out.append((f.magnitude * 27000.0, float(e[w].mean()), float(np.abs(e[w]).max())))
    return out


@pytest.mark.parametrize("case", range(len(RPM_CASES)))
def test_rpm_sensor_reconstruction_removes_the_offset(case):
    from turbojet_shared.scenario import load_scenario

    sc = RPM_CASES[case]
    faults = list((load_scenario(sc) if isinstance(sc, str) else sc).faults)
    cols_on, m_on = run(sc)
    cols_off, _ = run(sc, ftc=False)
    for bias, mean, _ in _offsets(cols_on, faults):
        assert abs(mean) < 0.10 * abs(bias), (bias, mean)
    for bias, mean, _ in _offsets(cols_off, faults, last=1.0):
        # without reconstruction the loop holds the *measured* RPM at the reference (the
        # integral action needs a few seconds to get there)
        assert abs(mean + bias) < 0.15 * abs(bias), (bias, mean)
    assert m_on["false_alarms"] == 0
    assert (cols_on["mode"][cols_on["t"] > faults[0].onset_s + 0.5] == 2).all()


def test_no_chattering_in_nominal():
    """Bound: the SMC's fuel total variation over the 30 s nominal run is at most the PI's,
    and its tick-to-tick fuel changes stay below 1 g/s outside the reference steps."""
    cols_s, _ = run("nominal")
    cols_p, _ = run("nominal", controller="pi")
    tv_s = np.abs(np.diff(cols_s["fuel_cmd"])).sum()
    tv_p = np.abs(np.diff(cols_p["fuel_cmd"])).sum()
    assert tv_s <= tv_p
    t = cols_s["t"][1:]
    quiet = ((t > 3.0) & (t < 15.0)) | (t > 16.0)
    assert np.abs(np.diff(cols_s["fuel_cmd"]))[quiet].max() < 1.0


def test_trace_has_controller_internals():
    cols, m = run("paper-actuator")
    for c in ("s", "u_l", "u_n", "mode"):
        assert np.isfinite(cols[c]).all()
    t = cols["t"]
    assert (cols["mode"][(t > 7.1) & (t < 22.9)] == 1).all()  # ACTUATOR_ACCOMMODATED
    assert (cols["mode"][t < 6.9] == 0).all()
    assert m["controller"] == "smc"


@pytest.mark.parametrize("method", ["glr", "pam"])
def test_rpm_reconstruction_switches_in_and_out_bumplessly(method):
    """Switching the reconstruction in (bias detected) and out (bias cleared) adds no transient
    of its own: the integral state is never reset (only its integrand changes), the fuel command
    is back at its fault-free level within 0.1 s of the switch, and the engine feels at most a
    quarter of the bias for the few ticks before detection (without FTC: the whole bias)."""
    sc = make_scenario([("RPM", 3.0, 0.02), ("RPM", 8.0, 0.0)], ref=[[0.0, 27300.0]],
                       duration=12.0, seed=5)
    cols, m = run(sc, sensor_fd=method)
    u, mode, t = cols["fuel_cmd"], cols["mode"], cols["t"]
    e = cols["rpm_true"] - cols["rpm_ref"]
    switches = np.flatnonzero(np.diff(mode) != 0) + 1
    assert list(mode[switches]) == [2, 0], switches
    bias_rpm = 0.02 * 27000.0
    # in within 0.05 s; out within 0.05 s (GLR: an accepted -2 % increment) or after the
    # clear_ticks latch (PAM: its tau_hat follows the bias back to 0 meanwhile)
    latest_out = 5 if method == "glr" else 50 + 10
    for k_sw, onset, latest in zip(switches, (3.0, 8.0), (5, latest_out)):
        k_on = round(onset / 0.01)
        assert k_sw - k_on <= latest
        u_pre = u[k_on - 50 : k_on].mean()
        assert abs(u[k_sw + 10 : k_sw + 30].mean() - u_pre) < 0.3
        w = (t >= onset) & (t < onset + 1.0)
        assert np.abs(e[w]).max() < 0.25 * bias_rpm
    assert m["false_alarms"] == 0
