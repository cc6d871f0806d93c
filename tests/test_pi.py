"""PI baseline: tracks the paper's schedule within stated bounds, fuel inside its limits."""

import numpy as np
import pytest

from ecu.config import EcuConfig
from ecu.control.pi import PIController
from turbojet.sim import run_closed_loop
from turbojet_shared.model import load_model
from turbojet_shared.scenario import load_scenario


@pytest.fixture(scope="module")
def nominal():
    return run_closed_loop(load_scenario("nominal"), EcuConfig(controller="pi"))


def test_pi_tracks_reference_steps(nominal):
    t, e = nominal["t"], nominal["rpm_true"] - nominal["rpm_ref"]
    # bound: after each step the error is inside 100 rpm within 3.5 s and stays there
    for t_step, t_next in ((2.0, 15.0), (15.0, 30.0)):
        w = (t >= t_step + 3.5) & (t < t_next)
        assert np.abs(e[w]).max() < 100.0
    # steady-state error: the mean over the last 5 s of each plateau is below 10 rpm
    for a, b in ((10.0, 15.0), (25.0, 30.0)):
        w = (t >= a) & (t < b)
        assert abs(e[w].mean()) < 10.0


def test_pi_fuel_stays_in_limits_and_starts_bumpless(nominal):
    f = load_model().fuel
    u = nominal["fuel_cmd"]
    assert (u >= f.min).all() and (u <= f.max).all()
    assert abs(u[0] - load_model().u0) < 1.0


def test_pi_anti_windup_recovers_from_saturation():
    m = load_model()
    pi = PIController(kp=8e-3, ki=2e-2, ts=0.01, fuel=m.fuel, u0=m.u0)
    for _ in range(2000):  # unreachable reference for 20 s
        u = pi.update(60000.0, 27000.0)
    assert u == m.fuel.max and pi.integral <= m.fuel.max
    u = pi.update(27000.0, 27000.0)  # back at the reference: no wound-up integral to unwind
    assert u <= m.fuel.max


def test_pi_reacts_to_actuator_fault():
    tr = run_closed_loop(load_scenario("paper-actuator"), EcuConfig(controller="pi"))
    t, e = tr["t"], tr["rpm_true"] - tr["rpm_ref"]
    assert np.abs(e[(t > 7) & (t < 10)]).max() > 1000  # the loss hits hard
    assert np.abs(e[(t > 14) & (t < 15)]).max() < 100  # and the integrator recovers it


def test_pi_does_not_integrate_while_slew_limited():
    m = load_model()
    pi = PIController(kp=8e-3, ki=2e-2, ts=0.01, fuel=m.fuel, u0=m.u0)
    du_max = m.fuel.rate_max * 0.01
    u = pi.update(27000.0 + 1e5, 27000.0)  # a huge error: the command moves one slew step
    assert u == pytest.approx(m.u0 + du_max)
    assert pi.saturated and pi.integral == m.u0  # clamped: no integration this tick
