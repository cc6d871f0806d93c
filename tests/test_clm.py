"""Component-level model (plant_sim/clm.py, data plant_sim/data/clm.toml, docs/plant.md).

Calibration against the printed operating point (Han 2023 Sec. 4), conservation, Newton
convergence over the envelope, linearisation (checked against trims and a second step size),
envelope monotonicity, the quasi-steady time step (against the full 7-state ODE), robustness
to absurd inputs, and the data file's validation. Timing lives in benchmarks/bench_clm.py.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from plant_sim.clm import (
    ClmError,
    ClmState,
    ComponentLevelModel,
    default_clm_path,
    load_clm,
    read_clm_config,
)

PRINTED = np.array([27000.0, 3365.0, 167.0, 2976.0, 871.0, 1643.0, 743.0])
TEMPS = (2, 4, 6)
K0 = 273.15
ENVELOPE = list(range(19000, 29001, 1000))


@pytest.fixture(scope="module")
def clm() -> ComponentLevelModel:
    return load_clm()


@pytest.fixture(scope="module")
def design(clm):
    return clm.trim(27000.0)


@pytest.fixture(scope="module")
def lin27(clm):
    return clm.linearize(27000.0)


def kelvin(x: np.ndarray) -> np.ndarray:
    y = np.array(x, dtype=float)
    y[list(TEMPS)] += K0
    return y


# -- 1. calibration --------------------------------------------------------------------------------


def test_default_path_is_the_package_data_file():
    p = default_clm_path()
    assert p.is_file()
    assert p.parts[-3:] == ("plant_sim", "data", "clm.toml")


def test_trim_27000_lands_on_the_printed_operating_point(design):
    _, fuel, out = design
    assert out.converged
    assert fuel == pytest.approx(100.0, rel=0.01)
    # every state within 1 %: pressures and speed directly, temperatures in K and in degC
    np.testing.assert_allclose(kelvin(out.x), kelvin(PRINTED), rtol=0.01)
    np.testing.assert_allclose(out.x, PRINTED, rtol=0.01)
    # it is in fact exact (map scaling puts the design point on the print)
    np.testing.assert_allclose(out.x, PRINTED, rtol=1e-6)
    assert fuel == pytest.approx(100.0, rel=1e-6)


def test_design_point_sanity_numbers(clm, design):
    _, _, out = design
    assert clm.design_pr == pytest.approx(3.32, abs=0.01)
    assert clm.design_er == pytest.approx(1.81, abs=0.01)
    assert 0.74 < clm.design_eta_c_isentropic < 0.80  # ~0.78 with constant gamma
    assert 0.79 < clm.design_eta_t_isentropic < 0.87  # ~0.81 with constant gamma
    assert 5.0 < out.air_flow < 5.4  # ~5.2 kg/s from the burner balance
    assert out.fuel_air_ratio == pytest.approx(0.019, abs=0.001)
    assert out.burner_efficiency == pytest.approx(0.98, abs=1e-9)
    assert clm.design_power_c == pytest.approx(794e3, rel=0.02)
    assert 0.97 < clm.eta_m <= 1.0
    assert 2000.0 < out.thrust_N < 4500.0  # a 4.5 kN-class engine below its maximum
    assert 1.15 < out.surge_margin < 1.35
    assert not (out.surge or out.flameout or out.overspeed)


# -- 2. conservation -------------------------------------------------------------------------------


def relerr(a: float, b: float) -> float:
    return abs(a - b) / max(abs(a), abs(b))


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_steady_states_conserve_mass_energy_and_power(clm, seed):
    rng = np.random.default_rng(seed)
    for rpm in rng.uniform(17000.0, 30000.0, size=3):
        _, fuel, out = clm.trim(float(rpm))
        f = clm.flows(out.x, fuel)
        assert relerr(f["m_b"], f["m_c"]) < 1e-6  # V2: burner flow = compressor flow
        assert relerr(f["m_t"], f["m_c"] + f["m_f"]) < 1e-6  # V3: turbine = air + fuel
        assert relerr(f["m_n"], f["m_t"]) < 1e-6  # V4: nozzle = turbine
        assert relerr(f["e2_in"], f["e2_out"]) < 1e-6
        assert relerr(f["e3_in"], f["e3_out"]) < 1e-6  # burner: m h2 + eta_b m_f LHV = m3 h3
        assert relerr(f["e4_in"], f["e4_out"]) < 1e-6
        assert relerr(f["power_c"], clm.eta_m * f["power_t"]) < 1e-6  # rotor, paper Eq. 8
        assert f["t2_delivery"] == pytest.approx(out.x[2], abs=1e-6)
        assert f["t4_turbine"] == pytest.approx(out.x[6], abs=1e-6)
        # the full ODE is at rest there: every derivative ~ 0 against its state's scale/s
        assert np.all(np.abs(clm.derivatives(out.x, fuel)) < 1e-5 * kelvin(out.x))


def test_quasi_steady_gas_path_is_the_equilibrium_of_the_volumes(clm):
    """Off the operating line (rotor not in equilibrium) the volumes still balance and the
    rotor acceleration of the quasi-steady path equals the full ODE's."""
    rng = np.random.default_rng(7)
    for rpm, fuel in zip(rng.uniform(18000, 30000, 6), rng.uniform(40, 180, 6)):
        _, out = clm.gas_path(clm.state_at(float(rpm)), float(fuel))
        assert out.converged
        d = clm.derivatives(out.x, float(fuel))
        assert np.all(np.abs(d[1:]) < 1e-5 * kelvin(out.x)[1:])
        assert d[0] == pytest.approx(out.rpm_rate, rel=1e-5, abs=1e-3)
        f = clm.flows(out.x, float(fuel))
        assert relerr(f["m_t"], f["m_c"] + f["m_f"]) < 1e-6
        assert relerr(f["m_n"], f["m_t"]) < 1e-6


def test_derivatives_are_mass_and_energy_conservation_of_each_volume(clm):
    """Independent reconstruction on random (non-equilibrium) states: the mass and internal
    energy of each volume, rebuilt from P, T and the returned dP/dt, dT/dt, change by
    exactly the net mass and enthalpy flows (paper Eq. 9-10)."""
    rng = np.random.default_rng(11)
    cfg, gas, R = clm.cfg, clm.gas, clm.gas.r
    vols = (cfg.volumes.v2, cfg.volumes.v3, cfg.volumes.v4)
    _, fuel0, base = clm.trim(26000.0)
    for _ in range(5):
        x = base.x * (1.0 + rng.uniform(-0.03, 0.03, 7))
        fuel = fuel0 * (1.0 + rng.uniform(-0.2, 0.2))
        d = clm.derivatives(x, fuel)
        f = clm.flows(x, fuel)
        k = f["far"] / (1.0 + f["far"])
        for i, (ip, it, v, mass_net, e_net, kk) in enumerate((
            (1, 2, vols[0], f["m_c"] - f["m_b"], f["e2_in"] - f["e2_out"], 0.0),
            (3, 4, vols[1], f["m_b"] + f["m_f"] - f["m_t"], f["e3_in"] - f["e3_out"], k),
            (5, 6, vols[2], f["m_t"] - f["m_n"], f["e4_in"] - f["e4_out"], k),
        )):
            p, t = x[ip] * 100.0, x[it] + K0
            dp, dt = d[ip] * 100.0, d[it]
            m = p * v / (R * t)
            dm = v / (R * t) * dp - p * v / (R * t * t) * dt
            assert dm == pytest.approx(mass_net, rel=1e-9, abs=1e-9), f"mass of V{i + 2}"
            h, cp = gas.h_cp(t, kk)
            du = (cp - R) * dt
            assert m * du + (h - R * t) * dm == pytest.approx(e_net, rel=1e-8, abs=1e-3)


# -- 3. Newton over the envelope -------------------------------------------------------------------


def test_trim_converges_over_and_beyond_the_envelope(clm):
    for rpm in range(17000, 30001, 1000):
        st, fuel, out = clm.trim(float(rpm))
        assert out.converged
        assert st.rpm == rpm
        assert 20.0 < fuel < 200.0
        assert np.all(np.isfinite(out.x))


def test_trim_fuel_inverts_trim(clm):
    for rpm in (19000.0, 24000.0, 29000.0):
        _, fuel, out = clm.trim(rpm)
        st, out2 = clm.trim_fuel(fuel)
        assert st.rpm == pytest.approx(rpm, rel=1e-8)
        np.testing.assert_allclose(out2.x, out.x, rtol=1e-7)


@pytest.mark.parametrize("rpm", [17000.0, 19000.0, 23000.0, 27000.0, 29000.0, 30000.0])
def test_gas_path_converges_from_perturbed_warm_starts(clm, rpm):
    st, fuel, out = clm.trim(rpm)
    for f2, f4 in ((1.05, 1.05), (0.95, 0.95), (1.05, 0.95), (0.95, 1.05), (1.1, 1.0)):
        start = ClmState(st.rpm, st.p2 * f2, st.p4 * f4)
        _, o = clm.gas_path(start, fuel)
        assert o.converged
        assert o.iterations <= 8
        np.testing.assert_allclose(o.x, out.x, rtol=1e-7)
    # and a step from a perturbed warm start converges in few iterations overall
    _, o = clm.step(ClmState(st.rpm, st.p2 * 1.03, st.p4 * 0.97), fuel, 0.01)
    assert o.converged and o.iterations <= 15


def test_trim_outside_the_reachable_range_raises(clm):
    with pytest.raises(ClmError):
        clm.trim(1e6)
    with pytest.raises(ClmError):
        clm.trim(-5.0)
    with pytest.raises(ClmError):
        clm.trim_fuel(0.0)
    with pytest.raises(ClmError):
        clm.trim_fuel(1e5)


# -- 4. linearisation at 27 000 rpm ----------------------------------------------------------------


def test_linearisation_is_stable_with_one_slow_rotor_mode(lin27):
    ev = lin27.poles()
    assert np.all(ev.real < 0.0)
    assert lin27.rotor_pole() == pytest.approx(-20.8, rel=0.30)
    gas = ev[ev.real < lin27.rotor_pole() - 1e-9]
    assert len(gas) == 6 and np.all(gas.real < -300.0)  # gas-path modes: fast
    assert np.min(gas.real) > -1e5


def test_linearisation_gains_are_positive(lin27):
    g = lin27.state_gain()
    assert np.all(g > 0.0), g
    assert np.all(lin27.output_gain() > 0.0)
    assert g[0] == pytest.approx(108.0, rel=0.30)  # rpm per g/s of the reconstructed model
    np.testing.assert_array_equal(lin27.C @ np.arange(7.0), [0, 1, 2, 5, 6])
    np.testing.assert_array_equal(lin27.D, np.zeros(5))


def test_linearisation_matches_finite_differences_of_trims(clm, lin27):
    """-A^-1 B (Jacobians of the ODE) against d(steady state)/d(fuel) from two trims."""
    du = 0.5
    xp = clm.trim_fuel(lin27.u0 + du)[1].x
    xm = clm.trim_fuel(lin27.u0 - du)[1].x
    fd = (xp - xm) / (2.0 * du)
    np.testing.assert_allclose(lin27.state_gain(), fd, rtol=1e-3)


def test_linearisation_is_insensitive_to_the_step(clm, lin27):
    other = clm.linearize(27000.0, rel_step=1e-4)
    scale = np.max(np.abs(lin27.A), axis=0)  # per column
    assert np.max(np.abs(other.A - lin27.A) / scale) < 1e-3
    np.testing.assert_allclose(other.B, lin27.B, rtol=1e-3, atol=1e-6 * np.max(np.abs(lin27.B)))
    np.testing.assert_allclose(other.poles().real, lin27.poles().real, rtol=1e-3)


# -- 5. the envelope -------------------------------------------------------------------------------


def test_envelope_is_monotone_and_surge_free(clm):
    rows = []
    for rpm in ENVELOPE:
        _, fuel, out = clm.trim(float(rpm))
        rows.append((fuel, out.x[4], out.x[1], out.thrust_N, out.surge_margin))
        assert not (out.surge or out.flameout or out.overspeed)
    fuel, t3, p2, thrust, km = np.array(rows).T
    for name, col in (("fuel", fuel), ("T3", t3), ("P2", p2), ("thrust", thrust)):
        assert np.all(np.diff(col) > 0.0), name
    assert np.all(km > 1.0)


def test_rotor_pole_is_slower_at_low_speed(clm, lin27):
    low = clm.linearize(19000.0)
    assert np.all(low.poles().real < 0.0)
    assert abs(low.rotor_pole()) < abs(lin27.rotor_pole())


# -- 6. the time step ------------------------------------------------------------------------------


def test_step_holds_the_trim(clm, design):
    st, fuel, out = design
    s = st
    for _ in range(100):
        s, o = clm.step(s, fuel, 0.01)
        assert o.converged
    assert s.rpm == pytest.approx(st.rpm, rel=1e-6)
    np.testing.assert_allclose(o.x, out.x, rtol=1e-6)


def test_step_is_pure_and_deterministic(clm, design):
    st = design[0]
    before = dataclasses.replace(st)
    a = clm.step(st, 104.0, 0.01)
    b = clm.step(st, 104.0, 0.01)
    assert st == before
    assert a[0] == b[0]
    np.testing.assert_array_equal(a[1].x, b[1].x)


def test_fuel_step_raises_rpm_with_the_rotor_time_constant(clm, design):
    st = design[0]
    target = clm.trim_fuel(110.0)[0].rpm
    assert target > st.rpm
    s, rpm = st, [st.rpm]
    for _ in range(60):
        s, o = clm.step(s, 110.0, 0.01)
        assert o.converged
        rpm.append(s.rpm)
    rpm = np.array(rpm)
    assert np.all(np.diff(rpm) > 0.0)  # monotone
    assert np.all(rpm <= target + 1e-6)  # no overshoot
    assert rpm[-1] == pytest.approx(target, abs=1e-3 * (target - st.rpm))
    # time to 63 % of the change ~ the rotor time constant 1/20.8 s = 48 ms (+-30 %)
    t63 = 0.01 * np.argmax(rpm - st.rpm >= 0.632 * (target - st.rpm))
    assert 0.034 <= t63 <= 0.063


def test_step_follows_the_full_seven_state_ode(clm, design):
    """Singular perturbation: RK4 on the quasi-steady manifold against a stiff integration
    of f(x, u) (all seven states) for the same fuel step."""
    st, _, out = design
    sol = solve_ivp(lambda t, x: clm.derivatives(x, 110.0), (0.0, 0.2), out.x, method="Radau",
                    rtol=1e-8, atol=1e-6 * np.abs(out.x), dense_output=True)
    assert sol.success
    dev = clm.trim_fuel(110.0)[1].x - out.x
    s = st
    for k in range(1, 21):
        s, o = clm.step(s, 110.0, 0.01)
        err = np.abs(o.x - sol.sol(0.01 * k)) / np.abs(dev)
        assert err[0] < 0.01  # rpm within 1 % of the step's change at every sample
        assert np.all(err < 0.03)  # gas path within 3 % (the O(eps) of the fast modes)
        if k >= 10:
            assert np.all(err < 0.005)


def test_large_dt_is_substepped(clm, design):
    s, o = clm.step(design[0], 150.0, 3.0)
    assert o.converged
    assert s.rpm == pytest.approx(clm.trim_fuel(150.0)[0].rpm, rel=1e-6)
    # an absurdly long step ends once the rotor has settled (no 5e13 sub-steps)
    s, o = clm.step(design[0], 110.0, 1e12)
    assert o.converged
    assert s.rpm == pytest.approx(clm.trim_fuel(110.0)[0].rpm, rel=1e-6)


def finite(o) -> bool:
    vals = (*o.x, o.surge_margin, o.thrust_N, o.air_flow, o.fuel_air_ratio, o.rpm_rate)
    return all(math.isfinite(v) for v in vals)


def test_fuel_cut_is_a_flameout_and_runs_down(clm, design):
    s = design[0]
    for _ in range(200):
        s, o = clm.step(s, 0.0, 0.01)
        assert finite(o) and o.flameout
    assert 0.0 <= s.rpm < 5000.0
    s, o = clm.step(s, -20.0, 0.01)  # negative fuel is no fuel
    assert o.flameout and finite(o)


def test_absurd_fuel_does_not_raise(clm, design):
    s = design[0]
    for _ in range(20):
        s, o = clm.step(s, 1e4, 0.01)
        assert finite(o) and math.isfinite(s.rpm) and s.rpm >= 0.0
        assert o.flameout or o.surge or not o.converged
    assert o.flameout  # far beyond the rich limit


def test_overspeed_state_does_not_raise(clm, design):
    st = design[0]
    for start in (ClmState(1e5, st.p2, st.p4), ClmState(1e5, -1.0, 0.0)):
        s, o = clm.step(start, 100.0, 0.01)
        assert o.overspeed and finite(o) and math.isfinite(s.rpm)
        assert s.rpm > clm.rpm_max
    # a step that starts above the limit reports it even if it ends below
    s, o = clm.step(ClmState(31000.0, st.p2, st.p4), 100.0, 0.01)
    assert o.overspeed and o.converged and s.rpm < 31000.0
    s, o = clm.step(ClmState(29000.0, st.p2, st.p4), 100.0, 0.01)
    assert not o.overspeed
    # steady overspeed is a flag, not an error: the operating line continues above the limit
    assert clm.trim(31000.0)[2].overspeed


def test_rotor_at_rest_stays_at_rest(clm):
    s, o = clm.step(ClmState(0.0, 1013.25, 1013.25), 0.0, 0.01)
    assert s.rpm == 0.0 and finite(o)
    assert o.x[1] == pytest.approx(1013.25, abs=25.0)  # near ambient


def test_non_finite_inputs_raise(clm, design):
    with pytest.raises(ClmError):
        clm.step(design[0], math.nan, 0.01)
    with pytest.raises(ClmError):
        clm.step(design[0], 100.0, math.inf)


# -- 7. the data file ------------------------------------------------------------------------------


def edited(tmp_path: Path, old: str, new: str) -> Path:
    text = default_clm_path().read_text()
    assert old in text
    p = tmp_path / "clm_bad.toml"
    p.write_text(text.replace(old, new, 1))
    return p


@pytest.mark.parametrize(("old", "new", "field"), [
    ("surge_flow = 0.80", "surge_flow = -0.80", "compressor.surge_flow"),
    ("inertia = ", "inertia_kgm2 = ", "rotor.inertia"),  # missing + unknown key
    ("lean_far = 0.006", "lean_far = 0.006\nlean_limit = 0.01", "burner.lean_limit"),
    ("p3_hpa = 2976.0", "p3_hpa = 3976.0", "design"),  # P3 above P2
    ("t4_degc = 743.0", "t4_degc = 760.0", "mechanical efficiency"),  # power balance
])
def test_bad_data_names_file_and_field(tmp_path, old, new, field):
    p = edited(tmp_path, old, new)
    with pytest.raises(ClmError) as exc:
        load_clm(p)
    assert str(p) in str(exc.value)
    assert field in str(exc.value)


def test_unreadable_files_raise_clm_error(tmp_path):
    with pytest.raises(ClmError):
        load_clm(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("this is = = not toml")
    with pytest.raises(ClmError):
        read_clm_config(bad)
    assert issubclass(ClmError, ValueError)


def test_the_obem_table_is_bilinear_in_speed_and_fuel_ratio_clamped_to_its_grid():
    """QuasiSteadyTable.rotor_rate / gas_path (read as Python lists for speed) against scipy's
    RegularGridInterpolator on the same grid, inside and beyond the table (clamped)."""
    from scipy.interpolate import RegularGridInterpolator

    from turbojet_shared.envelope import QuasiSteadyTable

    t = QuasiSteadyTable.load()
    ndot = RegularGridInterpolator((t.rpm, t.ratio), t.ndot)
    gas = RegularGridInterpolator((t.rpm, t.ratio), t.gas)
    rng = np.random.default_rng(4)
    out = np.empty(6)
    for _ in range(300):
        rpm = float(rng.uniform(0.8 * t.rpm[0], 1.1 * t.rpm[-1]))
        u = float(rng.uniform(0.2, 2.0) * np.interp(rpm, t.rpm, t.u_ss))
        r = min(max(rpm, t.rpm[0]), t.rpm[-1])
        q = min(max(u / np.interp(r, t.rpm, t.u_ss), t.ratio[0]), t.ratio[-1])
        assert t.rotor_rate(rpm, u) == pytest.approx(float(ndot([[r, q]])[0]), rel=1e-12, abs=1e-9)
        np.testing.assert_allclose(t.gas_path(rpm, u, out), gas([[r, q]])[0], rtol=1e-12)
