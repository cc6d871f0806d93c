"""scripts/reading_search.py: the parser, the score, the pruning and the branch-and-bound.

Fast parts only (the whole search is the script's job). The branch-and-bound is checked on a
problem with a known answer: with the target set to engine.toml's own gains it must find
engine.toml's reading, so an empty answer on the CLM's target is not vacuous.
"""

from __future__ import annotations

import importlib.util
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import linprog

ROOT = Path(__file__).resolve().parents[1]


def _load():
    spec = importlib.util.spec_from_file_location("reading_search",
                                                  ROOT / "scripts" / "reading_search.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["reading_search"] = mod
    spec.loader.exec_module(mod)
    return mod


rs = _load()


@pytest.fixture(scope="module")
def pr():
    return rs.parse_print(None)  # the verbatim copy: the test does not need the paper text


@pytest.fixture(scope="module")
def space(pr):
    return rs.Space.from_print(pr)


@pytest.fixture(scope="module")
def ref():
    return rs.clm_reference()


@pytest.fixture(scope="module")
def recon():
    from turbojet_shared.model import load_model

    m = load_model(ROOT / "turbojet_shared" / "data" / "engine.toml")
    return m.A, m.B.ravel()


def test_parser_reads_the_print_as_printed(pr, space):
    assert len(pr.A) == 7 and all(len(r) == 7 for r in pr.A) and len(pr.B) == 7
    a = space.base_A()
    assert a[1, 3] == -15076.0 and a[5, 2] == 227480.0 and a[6, 6] == -7663.5
    assert a[1, 4] == 1681.8 and pr.A[1][4].well_formed
    # the two ill-formed tokens and their readings
    assert [(i, j) for i in range(7) for j in range(7) if not pr.A[i][j].well_formed] == [(0, 3)]
    a14 = sorted(r.value for r in space.a[0][3])
    assert -96.0 in a14 and 96.0 in a14 and 2096.0 in a14 and -9096.0 in a14 and len(a14) == 20
    assert sorted(r.value for r in space.b[5]) == [-51825.0, -5182.5, -518.25, -51.825, -5.1825]
    assert pr.B[2].printed_value == -9.48
    # a printed '-' is reliable: 27 sign candidates in A, 3 in B
    assert sum(x.sign_candidate for row in pr.A for x in row) == 27
    assert sum(x.sign_candidate for x in pr.B) == 3
    assert len(space.flip_entries()) == 26
    assert pr.c_states == (0, 1, 2, 4, 5)
    assert np.allclose(pr.D, [-0.3, -0.05, -0.003, -0.02, 0.003])
    names = [o[1] for o in rs.state_orders(pr)]
    assert names[0] == rs.STATES and len(names) == 3
    assert names[1][4] == "P4" and names[1][5] == "T4" and {names[1][3], names[1][6]} == {"P3", "T3"}


def test_parser_matches_the_paper_text_when_present(pr):
    if not rs.PAPER.is_file():
        pytest.skip("paper text not present")
    paper = rs.parse_print(rs.PAPER)
    assert [[x.text for x in r] for r in paper.A] == [[x.text for x in r] for r in pr.A]
    assert [x.text for x in paper.B] == [x.text for x in pr.B]


def test_parser_rejects_foreign_tokens():
    with pytest.raises(ValueError):
        rs.parse_numbers("4 . 9 x 12")


def test_reconstruction_is_one_of_the_readings(space, recon):
    A, B = recon
    notes, dev = space.describe(A, B)
    assert dev == 4, notes  # A14 '0' as '-', two lost '-', B6's separator
    found = False
    for Ab, _, _ in rs.neighbourhood(space, 2):
        if (np.abs(Ab - A).max(axis=(1, 2)) == 0).any():
            found = True
            break
    assert found
    Bm, _, _ = space.b_matrix()
    assert (np.abs(Bm - B[:, None]).max(0) == 0).any()


def test_score_ranks_the_clms_own_matrices_best(ref, recon):
    assert rs.evaluate(ref.A, ref.B, ref).S < 1e-12
    c = rs.evaluate(*recon, ref)
    assert 0.35 < c.S < 0.45 and c.mode.ok
    # the dimensionless term: factor 2 -> 1/3, a wrong sign -> 1, symmetric
    assert rs.sym_rel(2.0, 1.0) == pytest.approx(1 / 3)
    assert rs.sym_rel(0.5, 1.0) == pytest.approx(1 / 3)
    assert rs.sym_rel(-0.1, 1.0) == pytest.approx(1.0)
    # a CLM with one gain doubled scores worse than the CLM, better than a wrong sign
    g = rs.target(ref)
    s2 = rs.score(g * np.r_[1, 2, 1, 1, 1, 1, 1], ref.pole, ref)[0]
    sneg = rs.score(g * np.r_[1, -1, 1, 1, 1, 1, 1], ref.pole, ref)[0]
    assert 0 < s2 < sneg == pytest.approx(1 / 8)


def test_stability_and_rotor_mode_pruning(ref, recon, space):
    A, _ = recon
    assert rs.rotor_mode(A).ok
    assert not rs.rotor_mode(-A).ok and rs.rotor_mode(-A).why == "unstable"
    fast = A.copy()
    fast[0] *= 100.0  # rotor row scaled: the slow mode is no longer a 5 ms..0.5 s rotor mode
    assert not rs.rotor_mode(fast).ok
    assert rs.rotor_mode(ref.A).ok and rs.rotor_mode(ref.A).rpm_participation > 0.9
    # the batch version agrees with the single one, and some readings are pruned
    Ab = next(rs.neighbourhood(space, 1, chunk=400))[0]
    ok, pole = rs.rotor_modes(Ab)
    single = [rs.rotor_mode(a) for a in Ab]
    assert ok.tolist() == [m.ok for m in single]
    assert np.allclose(pole, [m.pole for m in single])
    assert 0 < ok.sum() < len(Ab)


def test_vertex_sets_give_the_lps_range():
    rng = np.random.default_rng(3)
    lo, hi = -rng.uniform(0.5, 2, 7), rng.uniform(0.5, 2, 7)
    for m in range(1, 7):
        E = rng.normal(size=(m, 7))
        E /= np.linalg.norm(E, axis=1)[:, None]
        f = E @ rng.uniform(lo, hi)
        P, valid = rs.vertex_sets(E[None], f[None], lo, hi)
        V = P[0][valid[0]]
        assert len(V) and np.allclose(E @ V.T, f[:, None], atol=1e-9)
        c = rng.normal(size=7)
        for sign in (1, -1):
            r = linprog(sign * c, A_eq=E, b_eq=f, bounds=list(zip(lo, hi)), method="highs")
            best = (V @ c).min() if sign > 0 else (V @ c).max()
            assert best == pytest.approx(sign * r.fun, abs=1e-8)
    # an empty polytope has no vertex
    E = np.array([[1.0, 0, 0, 0, 0, 0, 0]])
    P, valid = rs.vertex_sets(E[None], np.array([[5.0]]), lo, hi)
    assert not valid.any()


def test_branch_and_bound_finds_a_known_reading(space, ref, recon):
    """With the target set to engine.toml's own gains the search must find engine.toml."""
    A, B = recon
    g_rec = rs.scaled_gains(-np.linalg.solve(A, B), rs.STATES, ref)
    fake = replace(ref, gain={n: float(v) for n, v in zip(rs.STATES, g_rec)})
    lo, hi = rs.target_box(fake, rs.STATES, 1.05)
    r = rs.branch_and_bound(space, fake, rs.STATES, lo, hi)
    assert r.complete
    assert any(np.array_equal(a, A) and np.array_equal(b, B) for _, _, a, b in r.leaves)
    for s, g, a, b in r.leaves:  # every leaf really lies in the box
        gg = rs.scaled_gains(-np.linalg.solve(a, b), rs.STATES, fake)
        assert np.allclose(gg, g) and (gg >= lo * (1 - 1e-9)).all() and (gg <= hi * (1 + 1e-9)).all()
    cert = rs.certify(space, fake, rs.STATES, 0.02)
    assert cert.complete and any(np.array_equal(a, A) for _, _, a, _ in cert.leaves)
    assert all(s <= 0.02 for s, *_ in cert.leaves)


def test_no_reading_has_every_gain_within_a_factor_2_of_the_clm(space, ref):
    lo, hi = rs.target_box(ref, rs.STATES, 2.0)
    r = rs.branch_and_bound(space, ref, rs.STATES, lo, hi)
    assert r.complete and r.leaves == []
