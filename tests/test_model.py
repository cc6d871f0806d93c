"""The reconstructed engine model: discretisation and the physical checks of docs/model.md."""

import numpy as np
import pytest
from scipy.linalg import expm

from turbojet_shared.model import SENSORS, TS, EngineData, load_engine_data, load_model


@pytest.fixture(scope="module")
def cm():
    return load_model()


def test_zoh_matches_block_matrix_exponential(cm):
    # Independent ZOH: expm([[A, B], [0, 0]] Ts) = [[Phi, Gamma], [0, I]] (Van Loan).
    n = cm.A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n], M[:n, n:] = cm.A, cm.B
    E = expm(M * TS)
    dm = cm.discretize(TS)
    np.testing.assert_allclose(dm.Phi, E[:n, :n], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(dm.Gamma, E[:n, n:], rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(dm.C, cm.C)
    np.testing.assert_array_equal(dm.D, cm.D)


def test_continuous_model_is_stable_with_one_slow_rpm_mode(cm):
    ev = np.linalg.eigvals(cm.A)
    assert ev.real.max() < 0
    slow = ev[np.argmax(ev.real)]
    assert slow.imag == 0 and -25 < slow.real < -15  # ~48 ms rotor time constant
    assert np.sort(-ev.real)[1] > 500  # the gas path is at least 25x faster


def test_discrete_eigenvalues_are_exp_of_continuous(cm):
    dm = cm.discretize(TS)
    ev_d = np.sort(np.abs(np.linalg.eigvals(dm.Phi)))[::-1]
    ev_c = np.sort(np.abs(np.exp(np.linalg.eigvals(cm.A) * TS)))[::-1]
    np.testing.assert_allclose(ev_d[:3], ev_c[:3], rtol=1e-6)
    assert ev_d.max() < 1.0


def test_observable_and_stabilisable(cm):
    dm = cm.discretize(TS)
    assert np.linalg.matrix_rank(dm.observability_matrix()) == 7
    # PBH with the continuous A (scale free): every mode observable through C
    for lam in np.linalg.eigvals(cm.A):
        M = np.vstack([lam * np.eye(7) - cm.A, cm.C])
        assert np.linalg.svd(M, compute_uv=False)[-1] > 1e-6
    # the slow RPM mode is controllable; the fast ones are stable (stabilisable pair)
    lam = np.linalg.eigvals(cm.A)
    slow = lam[np.argmax(lam.real)]
    M = np.hstack([slow * np.eye(7) - cm.A, cm.B])
    assert np.linalg.svd(M, compute_uv=False)[-1] > 1e-3


def test_steady_state_gains_have_physical_signs(cm):
    g = cm.dc_gain()
    assert dict(zip(SENSORS, g > 0)) == {s: True for s in SENSORS}
    # every state rises with fuel, including the unmeasured P3 and T3
    assert (cm.state_dc_gain() > 0).all()
    assert 80 < g[0] < 150  # rpm per g/s
    np.testing.assert_allclose(cm.discretize(TS).dc_gain(), g, rtol=1e-8)


def test_printed_signs_give_unphysical_rpm_gain():
    # the reason for the reconstruction: with the printed A (960.8, 1099.9) RPM falls with fuel
    d = load_engine_data()
    A = np.array(d.A)
    A[1, 5], A[5, 0] = 960.8, 1099.9
    g = (np.array(d.C) @ np.linalg.solve(-A, np.array(d.B)) + np.array(d.D))
    assert g[0] < 0


def test_operating_point_and_y0(cm):
    np.testing.assert_array_equal(cm.y0, [27000.0, 3365.0, 167.0, 1643.0, 743.0])
    assert cm.fuel.min < cm.u0 < cm.fuel.max


def test_bad_model_data_names_the_field():
    d = load_engine_data().model_dump()
    d["A"] = d["A"][:6]
    with pytest.raises(ValueError, match="A has shape"):
        EngineData.model_validate(d)


def test_b_scale_gives_a_different_plant():
    assert load_model(b_scale=0.8).dc_gain()[0] == pytest.approx(0.8 * load_model().dc_gain()[0])
