#!/usr/bin/env python3
"""Search the readings of the garbled Sec. 4 print of Han (2023) for one closer to the CLM.

The paper's A (7x7) and B (7) went through a text extraction that split every number into
tokens and lost characters (``../shared/seed/NOTES.md``). This script

1. parses the printed tokens exactly as printed (from the paper text when it is present,
   otherwise from the verbatim copy below; the two are compared) with the grammar
   ``['-'] INT {',' GROUP} ['.' FRAC]``: ``- 15 , 076 . 0`` is -15076.0, ``1 , 681 . 8`` is
   1681.8, ``492 . 3 096 . 0`` is 492.3 followed by 096.0;
2. lists, for every entry, the readings the print admits (``PrintedNumber.readings``):

   * **sign**: a printed ``-`` is reliable; an entry printed without one may have lost it, so
     every unsigned entry is a sign candidate (27 in A, 3 in B);
   * **digits**: only ill-formed tokens are ambiguous. ``096 . 0`` has a leading zero, which is
     what the 3-digit group after a thousands separator looks like (``15 , 076 . 0``): it reads
     as 96.0 (the zero spurious, or the glyph of a lost minus: -96.0) or as k,096.0 with a lost
     leading group k = 1..9, either sign. ``- 5 , 1825`` has a 4-digit group after its
     separator: every position of the decimal point in 51825 is a reading (5.1825, 51.825,
     518.25, 5182.5, 51825; the natural ones are 51,825 and 5,182.5). Every other token is
     well formed (groups of three after a separator, one decimal point) and read as printed;
   * **rows**: A's rows mis-ordered by the extraction: the 21 swaps of two rows and the 6 cyclic
     shifts with B in place (this changes the gains); moved together with B's entries (the
     gains -A^-1 B do not change, only the dynamics: all 5040 orders);
   * **C**: the printed C selects states 1, 2, 3, 5, 6 for y = [RPM, P2, T2, P4, T4], the text
     1, 2, 3, 6, 7. Read as printed, the print's state order is [RPM, P2, T2, s4, P4, T4, s7]
     with {s4, s7} = {P3, T3}: the gains are then compared with the CLM's by those names;

   Each reading counts its departures from the print (one per lost '-', per lost or misplaced
   separator, per row swap; an ill-formed token costs at least one). engine.toml has 4;
3. prunes by stability of A and a physically meaningful slow rotor mode (``rotor_mode``);
4. scores each reading against the CLM's linearisation at 27 000 rpm (``score``);
5. searches: (a) exhaustively, every reading with up to ``--max-flips`` lost minus signs in A
   (with every reading of A14, every B reading and every state order: B is handled
   analytically, gains being linear in B for a fixed A); (b) the row swaps/shifts with up to
   ``--perm-flips`` lost signs; (c) exactly, by branch-and-bound over *all* sign and digit
   readings (no limit on departures): which readings have every gain within a factor F of the
   CLM's, and a certificate that no reading reaches half of engine.toml's score; (d) as a
   sensitivity test outside what the print admits, one entry's decimal point one place off.

Score (dimensionless, bounded per state so that no state can dominate): gains g_i in % per 1 %
fuel (temperatures in kelvin), compared with the CLM's g*_i by the symmetric relative difference

    d_i = |g_i - g*_i| / (|g_i| + |g*_i|)      in [0, 1]

0 for equal gains, tanh(|ln(g_i/g*_i)|/2) for gains of the same sign (1/3 for a factor 2, 0.82
for a factor 10) and 1 for a gain of the wrong sign. The rotor pole (slowest eigenvalue of A)
is compared the same way, and S is the mean of the eight terms:

    S = (d_RPM + d_P2 + d_T2 + d_P3 + d_T3 + d_P4 + d_T4 + d_pole) / 8.

Branch-and-bound: a reading's gains solve, row by row, sum_j A_ij x_j g_j + u0 b_i = 0, and the
readings of different rows are independent. A node fixes the readings of some rows; the gains
still possible form a box cut by those rows' hyperplanes, a polytope whose vertices are
computed exactly (``vertex_sets``). A row reading whose hyperplane misses the polytope is
dropped with its whole subtree; for the score certificate, so is a node whose lower bound
sum_i min d_i over the polytope exceeds the threshold (``certify`` splits the space into cases
by which states are far from the CLM so that every box is bounded).

    .venv/bin/python scripts/reading_search.py [--max-flips 4] [--perm-flips 2] [--full]

About 2 minutes on this machine; ``--full`` adds the certificate for the 27 swapped/shifted row
orders (about 30 minutes). Prints only; writes nothing.
"""

from __future__ import annotations

import argparse
import itertools
import math
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

STATES = ("RPM", "P2", "T2", "P3", "T3", "P4", "T4")
OUTPUTS = ("RPM", "P2", "T2", "P4", "T4")
TEMPS = ("T2", "T3", "T4")
K0 = 273.15
PAPER = Path("/work/shared/seed/000_dc68e6142dab0ceb.txt")

# Verbatim copy of the print (paper text, Sec. 4, the lines starting "A =" and "B ="), used when
# the paper text is not at hand; when it is, the tokens are read from it and compared with this.
PRINTED = {
    "A": ("4 . 9 - 1025 . 8 492 . 3 096 . 0 - 55 . 1 - 39 . 6 - 13 . 3 171 . 9 2545 . 0 - 6305 . 5 "
          "- 15 , 076 . 0 1 , 681 . 8 960 . 8 214 . 6 13 . 7 - 134 . 7 - 881 . 6 118 . 2 13 . 0 "
          "10 . 3 7 . 8 - 240 . 9 50 , 836 . 0 - 38 , 773 . 0 - 53 , 241 . 0 4494 . 3 - 121 . 4 "
          "7218 . 7 - 10 . 6 4132 . 8 - 2791 . 6 - 4518 . 2 - 241 . 5 37 . 1 78 . 3 1099 . 9 "
          "- 289 , 410 . 0 227 , 480 . 0 308 , 400 . 0 - 29 , 097 . 0 - 10 , 735 . 0 2011 . 6 "
          "146 . 1 - 39 , 549 . 0 32 , 277 . 0 41 , 596 . 0 3174 . 6 - 456 . 4 - 7663 . 5"),
    "C": "1 0 0 0 0 0 0 0 1 0 0 0 0 0 0 0 1 0 0 0 0 0 0 0 0 1 0 0 0 0 0 0 0 1 0",
    "B": "- 158 . 1 724 . 8 - 9 . 48 9164 . 2 5106 . 6 - 5 , 1825 - 732 . 2",
    "D": "- 0 . 3 - 0 . 05 - 0 . 003 - 0 . 02 0 . 003",
}


def _norm(s: str) -> str:
    return " ".join(s.replace("\xa0", " ").split())


def printed_text(paper: Path | None = PAPER) -> tuple[dict[str, str], str]:
    """The printed A, B, C, D token strings and where they came from.

    From the paper text: ``A = <A> , C = <C>`` on one line, ``B = <B> T , D = <D> , C d = ...``
    on the next. Raises ValueError if the paper's tokens differ from the verbatim copy."""
    if paper is None or not Path(paper).is_file():
        return dict(PRINTED), "verbatim copy in scripts/reading_search.py (paper text not found)"
    lines = [_norm(x) for x in Path(paper).read_text(encoding="utf-8").splitlines()]
    a_line = next(x for x in lines if x.startswith("A = ") and " , C = " in x)
    b_line = next(x for x in lines if x.startswith("B = ") and " , D = " in x)
    a, c = a_line[4:].split(" , C = ")
    b, rest = b_line[4:].split(" T , D = ")
    d = rest.split(" , C d")[0]
    got = {"A": a.strip(), "C": c.strip(), "B": b.strip(), "D": d.strip()}
    for key, text in got.items():
        if _norm(text) != _norm(PRINTED[key]):
            raise ValueError(f"the paper's {key} tokens differ from the verbatim copy")
    return got, f"paper text {paper}"


# --------------------------------------------------------------------------------------------
# Parsing the tokens
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Reading:
    value: float
    note: str  # how the print is read ("as printed", "lost '-'", "1,096.0: lost leading group")
    dev: int = 0  # departures from the print this reading needs (0 = read as printed)


@dataclass(frozen=True)
class PrintedNumber:
    """One number as the extraction printed it: ``['-'] INT {',' GROUP} ['.' FRAC]``."""

    text: str
    minus: bool
    groups: tuple[str, ...]
    frac: str | None

    @property
    def well_formed(self) -> bool:
        head, tail = self.groups[0], self.groups[1:]
        if len(head) > 1 and head.startswith("0"):
            return False  # a leading zero: the tail of "k,0xx"
        # a separator must split off groups of three
        return not (tail and (len(head) > 3 or any(len(g) != 3 for g in tail)))

    @property
    def sign_candidate(self) -> bool:
        """No '-' printed: it may have been lost. A printed '-' is reliable."""
        return not self.minus

    def magnitudes(self) -> list[Reading]:
        """The absolute values the digits admit, the reading as printed first. Every reading of
        an ill-formed token is one departure from the print."""
        digits = "".join(self.groups)
        frac = self.frac or ""
        printed = float(digits + ("." + frac if frac else ""))
        if self.well_formed:
            return [Reading(printed, "as printed", 0)]
        head = self.groups[0]
        if len(head) > 1 and head.startswith("0"):
            out = [Reading(printed, f"{printed:g}: leading '0' spurious", 1)]
            for k in range(1, 10):
                v = float(f"{k}{digits}" + ("." + frac if frac else ""))
                out.append(Reading(v, f"{k},{head}{'.' + frac if frac else ''}: lost leading "
                                      f"group '{k},'", 1))
            return out
        # misplaced separator: every position of the decimal point in the digit string
        allds = digits + frac
        out = []
        for p in range(1, len(allds) + 1):
            v = float(allds[:p] + "." + allds[p:]) if p < len(allds) else float(allds)
            out.append(Reading(v, f"{v:g}: separator misplaced", 1))
        out.sort(key=lambda r: -r.value)
        return out

    def readings(self) -> list[Reading]:
        """Signed readings: every magnitude with the printed sign, and with a lost '-' if no '-'
        was printed (one more departure; for a leading '0' read as the glyph of the lost '-',
        the two are one departure)."""
        out = []
        zero_glyph = len(self.groups[0]) > 1 and self.groups[0].startswith("0")
        for m in self.magnitudes():
            if self.minus:
                out.append(Reading(-m.value, m.note, m.dev))
                continue
            out.append(m)
            if zero_glyph and "spurious" in m.note:
                out.append(Reading(-m.value, f"{m.value:g}: the '0' is the glyph of a lost '-'",
                                   1))
            else:
                note = (m.note + "; " if m.dev else "") + "lost '-'"
                out.append(Reading(-m.value, note, m.dev + 1))
        return out

    @property
    def printed_value(self) -> float:
        """The reading with the printed sign and the first magnitude (as printed)."""
        v = self.magnitudes()[0].value
        return -v if self.minus else v


_TOKEN = re.compile(r"\d+|[-,.]")


def parse_numbers(text: str) -> list[PrintedNumber]:
    """Parse a run of printed numbers; raises ValueError on tokens outside the grammar."""
    tok = _TOKEN.findall(text.replace("\xa0", " "))
    if "".join(tok) != "".join(text.split()).replace("\xa0", ""):
        raise ValueError("unexpected characters in the printed matrix")
    out, i = [], 0
    while i < len(tok):
        start = i
        minus = tok[i] == "-"
        i += minus
        if i >= len(tok) or not tok[i].isdigit():
            raise ValueError(f"expected digits at token {i}: {tok[start:i + 2]}")
        groups = [tok[i]]
        i += 1
        while i + 1 < len(tok) and tok[i] == "," and tok[i + 1].isdigit():
            groups.append(tok[i + 1])
            i += 2
        frac = None
        if i + 1 < len(tok) and tok[i] == "." and tok[i + 1].isdigit():
            frac = tok[i + 1]
            i += 2
        out.append(PrintedNumber(" ".join(tok[start:i]), minus, tuple(groups), frac))
    return out


@dataclass(frozen=True)
class Print:
    A: tuple[tuple[PrintedNumber, ...], ...]  # 7 x 7
    B: tuple[PrintedNumber, ...]  # 7
    C: np.ndarray  # 5 x 7 as printed
    D: np.ndarray  # 5
    source: str

    @property
    def c_states(self) -> tuple[int, ...]:
        """0-based state index each printed row of C selects."""
        return tuple(int(np.argmax(r)) for r in self.C)


def parse_print(paper: Path | None = PAPER) -> Print:
    texts, source = printed_text(paper)
    a = parse_numbers(texts["A"])
    b = parse_numbers(texts["B"])
    d = parse_numbers(texts["D"])
    c = np.array([int(x) for x in texts["C"].split()], dtype=float)
    if len(a) != 49 or len(b) != 7 or len(d) != 5 or c.size != 35:
        raise ValueError(f"parsed {len(a)} A, {len(b)} B, {len(d)} D, {c.size} C numbers")
    return Print(A=tuple(tuple(a[7 * i:7 * i + 7]) for i in range(7)), B=tuple(b),
                 C=c.reshape(5, 7), D=np.array([x.printed_value for x in d]), source=source)


# --------------------------------------------------------------------------------------------
# Reference (CLM), state orders, score, rotor mode
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Reference:
    """The CLM's linearisation, by state name, and the operating point used for scaling."""

    xref: dict[str, float]  # absolute value for the % scaling (temperatures in K)
    u0: float
    gain: dict[str, float]  # CLM steady-state gains, % per 1 % fuel
    pole: float  # CLM rotor pole, rad/s
    A: np.ndarray
    B: np.ndarray


def clm_reference(rpm: float = 27000.0) -> Reference:
    from plant_sim.clm import load_clm

    lp = load_clm().linearize(rpm)
    xref = {n: float(lp.x0[i] + (K0 if n in TEMPS else 0.0)) for i, n in enumerate(STATES)}
    g = lp.state_gain()
    gain = {n: float(g[i] * lp.u0 / xref[n]) for i, n in enumerate(STATES)}
    return Reference(xref=xref, u0=float(lp.u0), gain=gain, pole=lp.rotor_pole(),
                     A=np.array(lp.A), B=np.array(lp.B))


def state_orders(pr: Print) -> list[tuple[str, tuple[str, ...]]]:
    """State-name hypotheses for the print's seven rows/columns.

    "text": Eq. 11's order. If the printed C selects other states than the text's (1,2,3,6,7),
    the print's order puts the outputs where C selects them and P3/T3 (the states that are not
    outputs) in the two remaining places, both ways."""
    orders = [("text", STATES)]
    sel = pr.c_states
    if sel != (0, 1, 2, 5, 6):
        rest = [i for i in range(7) if i not in sel]
        for a, b in (("P3", "T3"), ("T3", "P3")):
            names = [""] * 7
            for out, i in zip(OUTPUTS, sel):
                names[i] = out
            names[rest[0]], names[rest[1]] = a, b
            label = "C as printed (" + ",".join(str(i + 1) for i in sel) + f"; s{rest[0]+1}={a})"
            orders.append((label, tuple(names)))
    return orders


def sym_rel(g, ref):
    """Symmetric relative difference |g - r| / (|g| + |r|), elementwise, in [0, 1]."""
    g = np.asarray(g, dtype=float)
    ref = np.asarray(ref, dtype=float)
    den = np.abs(g) + np.abs(ref)
    return np.where(den > 0, np.abs(g - ref) / np.where(den > 0, den, 1.0), 0.0)


@dataclass(frozen=True)
class RotorMode:
    ok: bool
    pole: float  # real part of the slowest eigenvalue
    why: str
    max_real: float
    separation: float  # |second slowest| / |slowest|
    rpm_participation: float


def rotor_mode(A: np.ndarray, ev: np.ndarray | None = None, *, rpm_index: int = 0,
               lo: float = -200.0, hi: float = -2.0, min_separation: float = 5.0,
               min_participation: float = 0.5) -> RotorMode:
    """Stability and a physically meaningful slow rotor mode.

    Required: every eigenvalue in the open left half plane; the slowest eigenvalue real, with a
    time constant 5 ms ... 0.5 s (lo <= pole <= hi rad/s), at least ``min_separation`` times
    slower than the next (the gas path is fast against the rotor: 31x in the CLM, 38x in the
    reconstruction); and the RPM state's participation factor in it >= ``min_participation``
    (0.98 in the CLM): the slow mode is the rotor's."""
    if ev is None:
        ev = np.linalg.eigvals(A)
    mr = float(np.max(ev.real))
    order = np.argsort(-ev.real)
    slow = ev[order[0]]
    nxt = ev[order[1]]
    sep = float(abs(nxt.real) / abs(slow.real)) if slow.real != 0 else 0.0
    if mr >= 0:
        return RotorMode(False, float(slow.real), "unstable", mr, sep, 0.0)
    if abs(slow.imag) > 1e-9 * abs(slow.real):
        return RotorMode(False, float(slow.real), "slowest mode oscillatory", mr, sep, 0.0)
    if not lo <= slow.real <= hi:
        return RotorMode(False, float(slow.real), "slowest mode out of range", mr, sep, 0.0)
    if sep < min_separation:
        return RotorMode(False, float(slow.real), "no time-scale separation", mr, sep, 0.0)
    w, v = np.linalg.eig(A)
    k = int(np.argmax(w.real))
    try:
        left = np.linalg.inv(v)[k]
    except np.linalg.LinAlgError:
        return RotorMode(False, float(slow.real), "defective", mr, sep, 0.0)
    p = np.abs(v[:, k] * left)
    part = float(p[rpm_index] / p.sum())
    if part < min_participation:
        return RotorMode(False, float(slow.real), "slow mode is not the rotor's", mr, sep, part)
    return RotorMode(True, float(slow.real), "ok", mr, sep, part)


def scaled_gains(g_abs: np.ndarray, names: tuple[str, ...], ref: Reference) -> np.ndarray:
    """Gains per g/s (print's state order) to % per 1 % fuel, in the CLM's name order."""
    g = np.asarray(g_abs, dtype=float)
    out = np.empty(g.shape)
    for i, n in enumerate(names):
        j = STATES.index(n)
        out[..., j] = g[..., i] * ref.u0 / ref.xref[n]
    return out


def target(ref: Reference) -> np.ndarray:
    return np.array([ref.gain[n] for n in STATES])


def score(g_pct: np.ndarray, pole: float, ref: Reference) -> tuple[float, np.ndarray]:
    """(S, d) for gains in % per 1 % fuel in STATES order and a rotor pole."""
    d = sym_rel(g_pct, target(ref))
    dp = float(sym_rel(pole, ref.pole))
    return float((d.sum() + dp) / 8.0), np.append(d, dp)


@dataclass
class Candidate:
    S: float
    order: str
    names: tuple[str, ...]
    A: np.ndarray
    B: np.ndarray
    gains: np.ndarray  # % per 1 % fuel, STATES order
    mode: RotorMode
    notes: list[str] = field(default_factory=list)
    perm: tuple[int, ...] | None = None


def evaluate(A: np.ndarray, B: np.ndarray, ref: Reference, names: tuple[str, ...] = STATES,
             order: str = "text", notes: list[str] | None = None) -> Candidate:
    """Score one (A, B) read in the state order ``names``."""
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float).ravel()
    g = scaled_gains(-np.linalg.solve(A, B), names, ref)
    mode = rotor_mode(A, rpm_index=names.index("RPM"))
    S, _ = score(g, mode.pole, ref)
    return Candidate(S, order, names, A, B, g, mode, list(notes or []))


# --------------------------------------------------------------------------------------------
# The reading space
# --------------------------------------------------------------------------------------------


@dataclass
class Space:
    """Readings of every entry: ``a[i][j]`` and ``b[i]`` are lists of Reading."""

    pr: Print
    a: list[list[list[Reading]]]
    b: list[list[Reading]]
    b_all_signs: bool = False

    @classmethod
    def from_print(cls, pr: Print, *, b_all_signs: bool = False) -> Space:
        a = [[list(x.readings()) for x in row] for row in pr.A]
        b = []
        for x in pr.B:
            rs = list(x.readings())
            if b_all_signs and x.minus:  # NOTES.md's search: every sign of B, printed or not
                rs += [Reading(-r.value, r.note + "; printed '-' dropped", r.dev + 1)
                       for r in rs]
            b.append(rs)
        return cls(pr, a, b, b_all_signs)

    def flip_entries(self) -> list[tuple[int, int]]:
        """Well-formed entries without a printed '-': read with their printed magnitude, either
        sign (a flip = one lost '-')."""
        return [(i, j) for i in range(7) for j in range(7)
                if self.pr.A[i][j].sign_candidate and self.pr.A[i][j].well_formed]

    def multi_entries(self) -> list[tuple[int, int]]:
        """Ill-formed entries (several magnitudes): every reading enumerated."""
        return [(i, j) for i in range(7) for j in range(7) if not self.pr.A[i][j].well_formed]

    def base_A(self) -> np.ndarray:
        return np.array([[x.printed_value for x in row] for row in self.pr.A])

    def b_matrix(self) -> tuple[np.ndarray, np.ndarray, list[list[str]]]:
        """Every combination of B readings as columns (7, nB), their departures, notes."""
        cols, devs, notes = [], [], []
        for combo in itertools.product(*self.b):
            cols.append([r.value for r in combo])
            devs.append(sum(r.dev for r in combo))
            notes.append([f"B{i + 1}={r.value:g} ({r.note})" for i, r in enumerate(combo)
                          if r.dev])
        return np.array(cols).T, np.array(devs), notes

    def row_readings(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Every reading of A's row k: values (n, 7) and departures (n,)."""
        combos = list(itertools.product(*self.a[k]))
        return (np.array([[r.value for r in c] for c in combos]),
                np.array([sum(r.dev for r in c) for c in combos]))

    def size(self) -> dict[str, int]:
        na = math.prod(len(r) for row in self.a for r in row)
        nb = math.prod(len(r) for r in self.b)
        return {"A": na, "B": nb}

    def describe(self, A: np.ndarray, B: np.ndarray) -> tuple[list[str], int]:
        """Departures of (A, B) from the print (read in place), and their count."""
        notes, dev = [], 0
        for i in range(7):
            for j in range(7):
                r = next((r for r in self.a[i][j] if r.value == A[i, j]), None)
                if r is None:
                    notes.append(f"A{i + 1}{j + 1}={A[i, j]:g} (not a reading of the print)")
                    dev += 99
                elif r.dev:
                    notes.append(f"A{i + 1}{j + 1}={r.value:g} ({r.note})")
                    dev += r.dev
        for i in range(7):
            r = next((r for r in self.b[i] if r.value == B[i]), None)
            if r is None:
                notes.append(f"B{i + 1}={B[i]:g} (not a reading of the print)")
                dev += 99
            elif r.dev:
                notes.append(f"B{i + 1}={r.value:g} ({r.note})")
                dev += r.dev
        return notes, dev


def perm_dev(perm: tuple[int, ...]) -> int:
    """Transpositions needed to produce a permutation (7 - number of cycles)."""
    seen, cycles = set(), 0
    for s in range(len(perm)):
        if s not in seen:
            cycles += 1
            while s not in seen:
                seen.add(s)
                s = perm[s]
    return len(perm) - cycles


# --------------------------------------------------------------------------------------------
# Vectorised admissibility (stability and rotor mode) for a batch of A's
# --------------------------------------------------------------------------------------------


def rotor_modes(As: np.ndarray, *, lo: float = -200.0, hi: float = -2.0,
                min_separation: float = 5.0, min_participation: float = 0.5,
                rpm_index: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(admissible (n,), slowest real part (n,)) for A's (n, 7, 7): the batch version of
    :func:`rotor_mode` (same criteria)."""
    w, v = np.linalg.eig(As)
    n = len(As)
    order = np.argsort(-w.real, axis=1)
    slow = w[np.arange(n), order[:, 0]]
    nxt = w[np.arange(n), order[:, 1]]
    pole = slow.real
    with np.errstate(divide="ignore", invalid="ignore"):
        sep = np.abs(nxt.real) / np.abs(slow.real)
    ok = ((w.real.max(1) < 0) & (np.abs(slow.imag) <= 1e-9 * np.abs(slow.real))
          & (pole >= lo) & (pole <= hi) & (sep >= min_separation))
    if ok.any():
        idx = np.nonzero(ok)[0]
        vv = v[idx]
        cond = np.linalg.cond(vv)
        good = np.isfinite(cond) & (cond < 1e12)
        part = np.zeros(len(idx))
        if good.any():
            left = np.linalg.inv(vv[good])
            k = order[idx[good], 0]
            m = np.arange(good.sum())
            p = np.abs(vv[good][m, :, k] * left[m, k, :])
            part[good] = p[:, rpm_index] / p.sum(1)
        ok[idx] = good & (part >= min_participation)
    return ok, pole


# --------------------------------------------------------------------------------------------
# Search 1: every reading with up to max_flips lost minus signs in A, every reading of the
# ill-formed entries, B analytically (all readings at once), every state order
# --------------------------------------------------------------------------------------------


@dataclass
class SearchResult:
    top: list[Candidate]
    top_p: list[Candidate]  # best "plausible" readings: all gains > 0, P2 and P3 within x3
    pareto: dict[int, float]  # departures -> best S of an admissible reading with that many
    pareto_p: dict[int, float]  # the same for the plausible readings
    complete_upto: int  # the neighbourhood holds every reading with up to this many departures
    n_A: int
    n_readings: int
    n_admissible_A: int
    seconds: float
    max_p2p3: dict


def _flip_sets(n: int, max_flips: int):
    for k in range(max_flips + 1):
        yield from itertools.combinations(range(n), k)


def neighbourhood(space: Space, max_flips: int, row_perms: list[tuple[int, ...]] | None = None,
                  chunk: int = 20000):
    """Yield (A (m,7,7), dev (m,), desc list) in chunks: every reading of the ill-formed
    entries times every set of <= max_flips lost '-' among the flip entries (times every row
    order in ``row_perms``: A[perm] with B in place)."""
    flips = space.flip_entries()
    multi = space.multi_entries()
    base = space.base_A()
    multi_choices = list(itertools.product(*[space.a[i][j] for i, j in multi]))
    perms = row_perms or [tuple(range(7))]
    ident = tuple(range(7))
    out_a, out_d, out_s = [], [], []
    for fs in _flip_sets(len(flips), max_flips):
        A = base.copy()
        for f in fs:
            A[flips[f]] = -A[flips[f]]
        for mc in multi_choices:
            A2 = A.copy()
            for (i, j), r in zip(multi, mc):
                A2[i, j] = r.value
            dev = len(fs) + sum(r.dev for r in mc)
            for perm in perms:
                out_a.append(A2 if perm == ident else A2[list(perm)])
                out_d.append(dev + perm_dev(perm))
                out_s.append(perm)
                if len(out_a) >= chunk:
                    yield np.array(out_a), np.array(out_d), out_s
                    out_a, out_d, out_s = [], [], []
    if out_a:
        yield np.array(out_a), np.array(out_d), out_s


def search_neighbourhood(space: Space, ref: Reference, *, max_flips: int = 4, top: int = 10,
                         orders: list[tuple[str, tuple[str, ...]]] | None = None,
                         row_perms: list[tuple[int, ...]] | None = None) -> SearchResult:
    """Score every reading of the neighbourhood (vectorised; stability and rotor mode of every
    A), keep the best ``top`` overall and among the plausible readings (all seven gains
    positive, P2 and P3 within a factor 3 of the CLM's), the best score per number of
    departures, and the largest P2 and P3 gains of admissible all-positive readings per
    reading of the ill-formed entries."""
    t0 = time.perf_counter()
    orders = orders or [("text", STATES)]
    Bm, bdev, _ = space.b_matrix()
    tgt = target(ref)
    multi = space.multi_entries()
    b_multi = [k for k, x in enumerate(space.pr.B) if not x.well_formed]
    pool: list[tuple[float, np.ndarray, np.ndarray, int, tuple]] = []
    pool_p: list = []
    pareto: dict[int, float] = {}
    pareto_p: dict[int, float] = {}
    max_p2p3: dict = {}
    n_a = n_read = n_ok = 0

    def keep(pl: list, S: np.ndarray, Ab, dev, perms, oi) -> None:
        """Keep the best (A, state order) readings, each with its best B reading."""
        bb = np.argmin(S, axis=1)
        best = S[np.arange(len(S)), bb]
        k = min(top, int(np.isfinite(best).sum()))
        if k == 0:
            return
        for a in np.argpartition(best, k - 1)[:k]:
            b = int(bb[a])
            pl.append((float(best[a]), Ab[a], Bm[:, b], oi, perms[a], int(dev[a] + bdev[b])))
        pl.sort(key=lambda t: t[0])
        del pl[top:]

    for Ab, dev, perms in neighbourhood(space, max_flips, row_perms):
        n_a += len(Ab)
        ok, pole = rotor_modes(Ab)
        n_ok += int(ok.sum())
        dpole = sym_rel(pole, ref.pole)
        gabs = -np.einsum("nij,jb->nbi", np.linalg.inv(Ab), Bm)  # (n, nB, 7)
        devt = dev[:, None] + bdev[None, :]
        for oi, (_, names) in enumerate(orders):
            g = scaled_gains(gabs, names, ref)  # (n, nB, 7) in STATES order
            d = sym_rel(g, tgt)
            S = (d.sum(2) + dpole[:, None]) / 8.0
            S[~ok] = np.inf
            n_read += S.size
            pp = (d[..., 1] <= 0.5) & (d[..., 3] <= 0.5) & (g > 0).all(2)
            Sp = np.where(pp, S, np.inf)
            keep(pool, S, Ab, dev, perms, oi)
            keep(pool_p, Sp, Ab, dev, perms, oi)
            for dv in np.unique(devt):
                m = devt == dv
                for tab, arr in ((pareto, S), (pareto_p, Sp)):
                    v = float(arr[m].min()) if m.any() else np.inf
                    if np.isfinite(v) and v < tab.get(int(dv), np.inf):
                        tab[int(dv)] = v
            # the largest P2, P3 of admissible readings with all seven gains positive
            allpos = (g > 0).all(2) & ok[:, None]
            if allpos.any():
                aa, bb = np.nonzero(allpos)
                for a, b in zip(aa, bb):
                    key = tuple(abs(float(Ab[a][i, j])) for i, j in multi)
                    cur = max_p2p3.setdefault(key, [(-np.inf, None), (-np.inf, None)])
                    for c, col in enumerate((1, 3)):
                        if g[a, b, col] > cur[c][0]:
                            cur[c] = (float(g[a, b, col]), (g[a, b].copy(), orders[oi][0]))

    def to_cands(pl: list) -> list[Candidate]:
        out = []
        for S, A, B, oi, perm, dv in pl[:top]:
            label, names = orders[oi]
            c = evaluate(A, B, ref, names, label)
            Aprint = A if perm == tuple(range(7)) else A[np.argsort(perm)]
            notes, _ = space.describe(Aprint, B)
            if perm != tuple(range(7)):
                notes.append("A's rows in the order " + "".join(str(p + 1) for p in perm)
                             + " (B in place)")
            c.notes = notes + [f"{dv} departures"]
            c.perm = perm if perm != tuple(range(7)) else None
            out.append(c)
        return out

    # every reading has >= 1 departure per ill-formed token; A flips beyond max_flips and
    # row orders beyond those given are not enumerated
    n_ill = len(multi) + len(b_multi)
    return SearchResult(to_cands(pool), to_cands(pool_p), pareto, pareto_p,
                        max_flips + n_ill if not row_perms else 0, n_a, n_read, n_ok,
                        time.perf_counter() - t0, max_p2p3)


# --------------------------------------------------------------------------------------------
# Search 2: A's rows permuted together with B (gains unchanged, dynamics change)
# --------------------------------------------------------------------------------------------


def best_row_permutation(A: np.ndarray, B: np.ndarray, ref: Reference,
                         names: tuple[str, ...] = STATES) -> tuple[Candidate | None, int]:
    """Over all 5040 orders of the equations (rows of A and entries of B moved together, which
    leaves -A^-1 B unchanged): the admissible one with the best score, and how many are
    admissible."""
    perms = list(itertools.permutations(range(7)))
    As = np.array([A[list(p)] for p in perms])
    ok, pole = rotor_modes(As, rpm_index=names.index("RPM"))
    if not ok.any():
        return None, 0
    k = int(np.nonzero(ok)[0][np.argmin(sym_rel(pole[ok], ref.pole))])
    p = perms[k]
    c = evaluate(A[list(p)], B[list(p)], ref, names)
    c.perm = p
    return c, int(ok.sum())


# --------------------------------------------------------------------------------------------
# Search 3: exact branch-and-bound over every reading (no limit on departures)
# --------------------------------------------------------------------------------------------

_COMBOS: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def _combos(d: int):
    if d not in _COMBOS:
        J = np.array(list(itertools.combinations(range(7), d)), dtype=int).reshape(-1, d)
        Bi = np.array([[k for k in range(7) if k not in j] for j in J], dtype=int)
        S = np.array(list(itertools.product((0, 1), repeat=d)), dtype=int).reshape(-1, d)
        _COMBOS[d] = (J, Bi.reshape(len(J), 7 - d), S)
    return _COMBOS[d]


def vertex_sets(E: np.ndarray, f: np.ndarray, lo: np.ndarray, hi: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """Vertices of the polytopes {g : E_n g = f_n, lo <= g <= hi} for a batch n.

    E (n, m, 7) with independent unit rows, f (n, m). A vertex is a basic solution: m basic
    coordinates solve the equations with the other 7 - m at a bound. Returns points
    (n, K, 7) and a validity mask (n, K); a polytope is empty iff no point is valid, and a
    linear function's range over it is its range over the valid points (exact)."""
    n, m, _ = E.shape
    d = 7 - m
    span = hi - lo
    tol = 1e-9 * span
    if m == 0:
        J, _, S = _combos(7)
        P = lo + S * span
        return np.broadcast_to(P, (n,) + P.shape), np.ones((n, len(P)), dtype=bool)
    if d == 0:
        det = np.linalg.det(E)
        good = np.abs(det) > 1e-12
        g = np.zeros((n, 7))
        if good.any():
            g[good] = np.linalg.solve(E[good], f[good][..., None])[..., 0]
        valid = good & ((g >= lo - tol) & (g <= hi + tol)).all(1)
        return g[:, None, :], valid[:, None]
    J, Bi, S = _combos(d)
    nJ, ns = len(J), len(S)
    gJ = lo[J][:, None, :] + S[None, :, :] * span[J][:, None, :]  # (nJ, ns, d)
    EB = np.moveaxis(E[:, :, Bi], 2, 1)  # (n, nJ, m, m)
    EJ = np.moveaxis(E[:, :, J], 2, 1)  # (n, nJ, m, d)
    det = np.linalg.det(EB)
    good = np.abs(det) > 1e-12
    EB = np.where(good[..., None, None], EB, np.eye(m))
    rhs = f[:, None, :, None] - EJ @ np.swapaxes(gJ, 1, 2)[None]  # (n, nJ, m, ns)
    gB = np.linalg.solve(EB, rhs)  # (n, nJ, m, ns)
    gB = np.swapaxes(gB, 2, 3)  # (n, nJ, ns, m)
    P = np.empty((n, nJ, ns, 7))
    jj = np.arange(nJ)[:, None, None]
    ss = np.arange(ns)[None, :, None]
    P[:, jj, ss, J[:, None, :]] = gJ[None]
    P[:, jj, ss, Bi[:, None, :]] = gB
    lob, hib, tb = lo[Bi][None, :, None, :], hi[Bi][None, :, None, :], tol[Bi][None, :, None, :]
    valid = good[..., None] & ((gB >= lob - tb) & (gB <= hib + tb)).all(3)
    return P.reshape(n, nJ * ns, 7), valid.reshape(n, nJ * ns)


@dataclass
class BnbResult:
    leaves: list[tuple[float, np.ndarray, np.ndarray, np.ndarray]]  # (sum d, g, A, B)
    nodes: int
    seconds: float
    complete: bool


def branch_and_bound(space: Space, ref: Reference, names: tuple[str, ...], lo: np.ndarray,
                     hi: np.ndarray, *, threshold: float | None = None,
                     far: tuple[int, ...] = (), delta: float = 0.5,
                     perm: tuple[int, ...] | None = None, row_perm: bool = False,
                     max_leaves: int = 10000, time_limit: float | None = None) -> BnbResult:
    """Every reading whose gains (% per 1 % fuel, print's state order ``names``) lie in the
    box [lo, hi] and, with ``threshold``, whose sum of gain terms sum_i d_i is <= threshold.

    The gains of a reading solve sum_j A_kj x_j g_j + u0 b_i = 0 for every equation i, with
    A's row k = perm[i] (default the print's order; ``row_perm``: any unused row) and x_j the
    scaling value of state j. A node fixes the readings of some equations; the box cut by their
    hyperplanes is a polytope, computed exactly by its vertices. A child (one more equation) is
    kept only if its hyperplane meets the polytope and, with ``threshold``, the lower bound
    sum_i min d_i over its polytope (d_i at the point of the projection on axis i nearest to
    the CLM's gain, at least ``delta`` for the states in ``far``) does not exceed it; the
    bound also tightens the child's box (state i can use only the threshold's slack left by
    the others). Stability is not used for pruning: the leaves are every reading in the box,
    stable or not."""
    t0 = time.perf_counter()
    tgt = np.array([ref.gain[n] for n in names])
    xs = np.array([ref.xref[n] for n in names])
    far_mask = np.zeros(7, dtype=bool)
    far_mask[list(far)] = True
    rows = [space.row_readings(k)[0] for k in range(7)]
    bvals = [np.array([r.value for r in space.b[i]]) for i in range(7)]
    perm = tuple(range(7)) if perm is None else tuple(perm)

    def allowed(i: int) -> range | list[int]:
        return range(7) if row_perm else [perm[i]]

    cand: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}
    for i in range(7):
        for k in allowed(i):
            c = rows[k] * xs
            nr = np.linalg.norm(c, axis=1)
            nb = len(bvals[i])
            C = np.repeat(c / nr[:, None], nb, axis=0)
            R = (-(bvals[i][None, :] * ref.u0) / nr[:, None]).ravel()
            cand[(i, k)] = (C, R, np.repeat(np.arange(len(c)), nb),
                            np.tile(np.arange(nb), len(c)))
    counts = [sum(len(cand[(i, k)][0]) for k in allowed(i)) for i in range(7)]
    eq_order = sorted(range(7), key=lambda i: counts[i])
    leaves: list = []
    stats = {"nodes": 0}
    complete = True

    def dmin(P: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """Per polytope and state, the least d_i over the polytope (n, 7)."""
        mn = np.where(valid[..., None], P, np.inf).min(1)
        mx = np.where(valid[..., None], P, -np.inf).max(1)
        d = sym_rel(np.clip(tgt, mn, mx), tgt)
        return np.where(far_mask, np.maximum(d, delta), d)

    def tighten(lo_: np.ndarray, hi_: np.ndarray, dm: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
        """Box of the gains that can still satisfy sum d <= threshold."""
        slack = threshold - (dm.sum() - dm)
        slack = np.minimum(slack, 0.999999)
        lo2, hi2 = lo_.copy(), hi_.copy()
        for j in range(7):
            if slack[j] < 0.999:
                a, b = ratio_box(tgt[j:j + 1], max(slack[j], 0.0))
                lo2[j] = max(lo2[j], a[0])
                hi2[j] = min(hi2[j], b[0])
        return lo2, hi2

    def rec(depth: int, used: frozenset, E: np.ndarray, f: np.ndarray, lo_: np.ndarray,
            hi_: np.ndarray, V: np.ndarray, chosen: list) -> None:
        nonlocal complete
        if time_limit is not None and time.perf_counter() - t0 > time_limit:
            complete = False
            return
        i = eq_order[depth]
        Cs, Rs, meta = [], [], []
        for k in allowed(i):
            if k in used:
                continue
            C, R, ai, bi = cand[(i, k)]
            vals = C @ V.T
            tol = 1e-9 * (np.abs(vals).max(1) + np.abs(R) + 1e-300)
            hit = np.nonzero((vals.min(1) - tol <= R) & (R <= vals.max(1) + tol))[0]
            if len(hit):
                Cs.append(C[hit])
                Rs.append(R[hit])
                meta.extend((k, int(ai[h]), int(bi[h])) for h in hit)
        if not meta:
            return
        C = np.concatenate(Cs)
        R = np.concatenate(Rs)
        n = len(C)
        stats["nodes"] += n
        E2 = np.concatenate([np.broadcast_to(E, (n,) + E.shape), C[:, None, :]], axis=1)
        f2 = np.concatenate([np.broadcast_to(f, (n, len(f))), R[:, None]], axis=1)
        P, valid = vertex_sets(E2, f2, lo_, hi_)
        alive = valid.any(1)
        dm = None
        if threshold is not None and alive.any():
            dm = np.full((n, 7), np.inf)
            dm[alive] = dmin(P[alive], valid[alive])
            alive &= dm.sum(1) <= threshold
        for c in np.nonzero(alive)[0]:
            k, ai, bi = meta[c]
            ch = chosen + [(i, k, ai, bi)]
            if depth == 6:
                g = P[c][valid[c]][0]
                A = np.zeros((7, 7))
                B = np.zeros(7)
                for ii, kk, aa, bb in ch:
                    A[ii] = rows[kk][aa]
                    B[ii] = bvals[ii][bb]
                leaves.append((float(sym_rel(g, tgt).sum()), g, A, B))
                if len(leaves) >= max_leaves:
                    complete = False
                    return
                continue
            lo_c, hi_c, Pc = lo_, hi_, P[c][valid[c]]
            if dm is not None:
                lo_c, hi_c = tighten(lo_, hi_, dm[c])
                if (lo_c > lo_).any() or (hi_c < hi_).any():
                    if (lo_c > hi_c).any():
                        continue
                    Pn, vn = vertex_sets(E2[c:c + 1], f2[c:c + 1], lo_c, hi_c)
                    if not vn[0].any() or dmin(Pn, vn)[0].sum() > threshold:
                        continue
                    Pc = Pn[0][vn[0]]
            rec(depth + 1, used | {k}, E2[c], f2[c], lo_c, hi_c, Pc, ch)
            if len(leaves) >= max_leaves or (not complete and time_limit is not None):
                return

    V0, _ = vertex_sets(np.zeros((1, 0, 7)), np.zeros((1, 0)), lo, hi)
    rec(0, frozenset(), np.zeros((0, 7)), np.zeros(0), np.asarray(lo, float),
        np.asarray(hi, float), V0[0], [])
    return BnbResult(leaves, stats["nodes"], time.perf_counter() - t0, complete)


def ratio_box(t: np.ndarray, dmax: float) -> tuple[np.ndarray, np.ndarray]:
    """The gains g with d(g, t) <= dmax (< 1): [t (1-dmax)/(1+dmax), t (1+dmax)/(1-dmax)]."""
    r = (1.0 + dmax) / (1.0 - dmax)
    return t / r, t * r


@dataclass
class Certificate:
    D: float
    G: float
    cases: int
    nodes: int
    seconds: float
    leaves: list  # (sum d, g, A, B) with sum d <= D
    complete: bool


def certify(space: Space, ref: Reference, names: tuple[str, ...], D: float, *,
            G: float = 100.0, delta: float = 0.6, perm: tuple[int, ...] | None = None,
            time_limit: float | None = None) -> Certificate:
    """All readings (every sign and digit reading, in the row order ``perm``; no limit on the
    number of departures) whose seven gain terms sum to sum_i d_i <= D, among readings whose
    gains all lie in [-G, G] % per 1 % fuel.

    Case split on the set F of "far" states (d_i > delta): then sum_i d_i > |F| delta, so
    |F| < D / delta, and every other state has d_i <= min(delta, D - |F| delta): a box around
    the CLM's gain. The far states get the whole [-G, G]. Every reading lies in exactly one
    case, so no leaf in any case proves that no reading has sum_i d_i <= D."""
    t0 = time.perf_counter()
    tgt = np.array([ref.gain[n] for n in names])
    leaves, nodes, cases, complete = [], 0, 0, True
    q = 0
    while q * delta < D and q <= 7:
        near = min(delta, D - q * delta)
        for far in itertools.combinations(range(7), q):
            lo, hi = ratio_box(tgt, near)
            lo, hi = lo.copy(), hi.copy()
            for j in far:
                lo[j], hi[j] = -G, G
            left = None if time_limit is None else max(0.0, time_limit - (time.perf_counter()
                                                                          - t0))
            r = branch_and_bound(space, ref, names, lo, hi, threshold=D, far=far, delta=delta,
                                 perm=perm, time_limit=left)
            cases += 1
            nodes += r.nodes
            leaves += r.leaves
            complete &= r.complete
        q += 1
    leaves.sort(key=lambda x: x[0])
    return Certificate(D, G, cases, nodes, time.perf_counter() - t0, leaves, complete)


# --------------------------------------------------------------------------------------------
# Sensitivity, outside the admitted readings: one entry's decimal point one place off
# --------------------------------------------------------------------------------------------


def decimal_shift_search(space: Space, ref: Reference, *, max_flips: int = 2, top: int = 5
                         ) -> list[Candidate]:
    """Every reading of the neighbourhood (<= max_flips lost '-', text state order, print's
    row order) with any one entry of A or B multiplied by 10 or 0.1 (a digit or decimal point
    lost or misplaced in a token the print shows well formed: not a reading the print admits,
    a test of how far a single magnitude error could go)."""
    Bm, _, _ = space.b_matrix()
    tgt = target(ref)
    pool: list = []
    for Ab, _, _ in neighbourhood(space, max_flips, chunk=4000):
        for e in range(56):
            for fac in (10.0, 0.1):
                A2, B2 = Ab.copy(), Bm.copy()
                if e < 49:
                    A2[:, e // 7, e % 7] *= fac
                else:
                    B2[e - 49] *= fac
                ok, pole = rotor_modes(A2)
                if not ok.any():
                    continue
                A3 = A2[ok]
                g = scaled_gains(-np.einsum("nij,jb->nbi", np.linalg.inv(A3), B2), STATES, ref)
                S = (sym_rel(g, tgt).sum(2) + sym_rel(pole[ok], ref.pole)[:, None]) / 8.0
                a, b = np.unravel_index(np.argmin(S), S.shape)
                pool.append((float(S[a, b]), A3[a], B2[:, b], e, fac))
        pool.sort(key=lambda t: t[0])
        del pool[top * 20:]
    out, seen = [], set()
    for S, A, B, e, fac in pool:
        key = (round(S, 6), e, fac)
        if key in seen:
            continue
        seen.add(key)
        c = evaluate(A, B, ref)
        A0, B0 = A.copy(), B.copy()
        name = f"A{e // 7 + 1}{e % 7 + 1}" if e < 49 else f"B{e - 48}"
        if e < 49:
            A0[e // 7, e % 7] /= fac
        else:
            B0[e - 49] /= fac
        notes, dev = space.describe(A0, B0)
        c.notes = [f"{name} x {fac:g} (not a reading of the print)"] + notes + [
            f"{dev} departures + the shift"]
        out.append(c)
        if len(out) >= top:
            break
    return out


# --------------------------------------------------------------------------------------------
# Printing
# --------------------------------------------------------------------------------------------


def _fmt(g) -> str:
    return " ".join(f"{v:7.3f}" for v in g)


def print_candidates(title: str, cands: list[Candidate], ref: Reference,
                     recon: Candidate | None = None) -> None:
    print(f"\n{title}")
    print(f"{'':4} {'S':>6}   % per 1 % fuel: " + " ".join(f"{n:>7}" for n in STATES)
          + "    pole")
    print(f"{'CLM':>4} {0.0:6.3f}   {'':15} {_fmt(target(ref))} {ref.pole:7.1f}")
    if recon is not None:
        print(f"{'rec':>4} {recon.S:6.3f}   {'':15} {_fmt(recon.gains)} {recon.mode.pole:7.1f}")
    for r, c in enumerate(cands, 1):
        print(f"{r:>4} {c.S:6.3f}   {'':15} {_fmt(c.gains)} {c.mode.pole:7.1f}")
        print(f"{'':8}[{c.order}] " + "; ".join(c.notes))


def extraction_perms() -> list[tuple[int, ...]]:
    """Row orders a mis-ordered extraction plausibly produces: the 21 swaps of two rows and the
    6 cyclic shifts (plus the identity)."""
    perms = [tuple(range(7))]
    for a, b in itertools.combinations(range(7), 2):
        p = list(range(7))
        p[a], p[b] = p[b], p[a]
        perms.append(tuple(p))
    for s in range(1, 7):
        perms.append(tuple(int(x) for x in (np.arange(7) + s) % 7))
    return perms


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    ap.add_argument("--paper", type=Path, default=PAPER, help="paper text (default: the seed)")
    ap.add_argument("--max-flips", type=int, default=4,
                    help="lost '-' in A in the exhaustive neighbourhood (default 4)")
    ap.add_argument("--perm-flips", type=int, default=2,
                    help="lost '-' combined with the row swaps/shifts (default 2)")
    ap.add_argument("--top", type=int, default=8)
    ap.add_argument("--full", action="store_true",
                    help="(b) also in the 27 swapped/shifted row orders (slow: ~30 min)")
    ap.add_argument("--G", type=float, default=100.0,
                    help="branch-and-bound: gains beyond +-G %% per 1 %% fuel are excluded")
    ap.add_argument("--b-all-signs", action="store_true",
                    help="also let B's printed '-' be wrong (NOTES.md's search)")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()

    pr = parse_print(args.paper)
    space = Space.from_print(pr, b_all_signs=args.b_all_signs)
    ref = clm_reference()
    orders = state_orders(pr)
    print(f"print read from: {pr.source}")

    print("\n== 1. The print, token by token ==")
    for i, row in enumerate(pr.A):
        print(f"A{i + 1}: " + " ".join(f"{x.text:>15}{'' if x.minus else ('?' if x.well_formed else '!')}"
                                       for x in row))
    print("B : " + " ".join(f"{x.text:>15}{'' if x.minus else ('?' if x.well_formed else '!')}"
                            for x in pr.B))
    print("    (no mark: '-' printed, reliable;  ? = no '-' printed: may have lost it;"
          "  ! = ill-formed digits)")
    for i in range(7):
        for j in range(7):
            if not pr.A[i][j].well_formed:
                print(f"    A{i + 1}{j + 1} '{pr.A[i][j].text}' reads: "
                      + ", ".join(f"{r.value:g}" for r in space.a[i][j]))
    for i, x in enumerate(pr.B):
        if not x.well_formed:
            print(f"    B{i + 1} '{x.text}' reads: " + ", ".join(f"{r.value:g}"
                                                             for r in space.b[i]))
    print(f"    C as printed selects states {[s + 1 for s in pr.c_states]}; the text's "
          "y = [RPM, P2, T2, P4, T4] needs [1, 2, 3, 6, 7]")

    sz = space.size()
    n_sa = sum(x.sign_candidate for row in pr.A for x in row)
    print("\n== 2. The search space ==")
    print(f"A: {n_sa} sign candidates and A14's {len(space.pr.A[0][3].magnitudes())} "
          f"magnitudes -> {sz['A']:.4g} readings; B: {sz['B']} readings; state orders: "
          f"{len(orders)} ({', '.join(o[0] for o in orders)})")
    print("rows: A's 7 rows in any of 5040 orders with B in place (changes the gains), or "
          "moved with B (gains unchanged, dynamics change)")
    print(f"total: {sz['A'] * sz['B'] * len(orders):.4g} readings in the print's row order, "
          f"{sz['A'] * sz['B'] * len(orders) * 5040:.4g} with every row order")

    from turbojet_shared.model import load_model

    rm = load_model(ROOT / "turbojet_shared" / "data" / "engine.toml")
    recon = evaluate(rm.A, rm.B.ravel(), ref)
    rnotes, rdev = space.describe(rm.A, rm.B.ravel())
    recon.notes = rnotes + [f"{rdev} departures"]
    clm_self = evaluate(ref.A, ref.B, ref)
    print(f"\nscore S of the CLM's own A, B: {clm_self.S:.1e}; of engine.toml: {recon.S:.3f} "
          f"({rdev} departures: {'; '.join(rnotes)})")
    print("   engine.toml's terms d_i: " + " ".join(
        f"{n} {v:.2f}" for n, v in zip(STATES + ("pole",),
                                        score(recon.gains, recon.mode.pole, ref)[1])))
    half = recon.S / 2

    print(f"\n== 3. Exhaustive neighbourhood: <= {args.max_flips} lost '-' among A's "
          f"{len(space.flip_entries())} well-formed unsigned entries x every reading of A14 x "
          f"every B reading x {len(orders)} state orders ==")
    res = search_neighbourhood(space, ref, max_flips=args.max_flips, top=args.top,
                               orders=orders)
    print(f"{res.n_A} A matrices ({res.n_admissible_A} admissible: stable, rotor mode), "
          f"{res.n_readings:.3g} readings, {res.seconds:.1f} s")
    print_candidates("best readings (S: mean of the 7 gain terms and the pole term):",
                     res.top, ref, recon)
    print_candidates("best plausible readings (all seven gains positive, P2 and P3 within a "
                     "factor 3 of the CLM's):", res.top_p[:5], ref, recon)
    print(f"\nbest S by number of departures from the print (engine.toml: {rdev}, S "
          f"{recon.S:.3f}); complete up to {res.complete_upto} departures, partial beyond:")
    ks = sorted(res.pareto)
    print("   departures " + " ".join(f"{k:>6}" for k in ks))
    print("   any        " + " ".join(f"{res.pareto[k]:6.3f}" for k in ks))
    print("   plausible  " + " ".join(
        f"{res.pareto_p[k]:6.3f}" if k in res.pareto_p else f"{'-':>6}" for k in ks))
    print("\nlargest P2 and P3 gains of admissible readings with all seven gains positive, by "
          "reading of A14 (any B, any state order), with the reading's seven gains:")
    for key in sorted(res.max_p2p3):
        (p2, (g2, o2)), (p3, (g3, o3)) = res.max_p2p3[key]
        print(f"   A14 {key[0]:>6g}: max P2 {p2:6.3f} [{_fmt(g2)}] {o2[:4]}")
        print(f"   {'':11} max P3 {p3:6.3f} [{_fmt(g3)}] {o3[:4]}")

    print(f"\n== 4. A's rows mis-ordered, B in place (21 swaps, 6 cyclic shifts) x <= "
          f"{args.perm_flips} lost '-' ==")
    res_p = search_neighbourhood(space, ref, max_flips=args.perm_flips, top=5, orders=orders,
                                 row_perms=extraction_perms()[1:])
    print(f"{res_p.n_A} A matrices ({res_p.n_admissible_A} admissible), {res_p.seconds:.1f} s")
    print_candidates("best readings:", res_p.top, ref, recon)

    print("\n== 5. A's rows and B's entries moved together (gains unchanged): the best "
          "admissible order for the readings above ==")
    for c in res.top[:3] + [recon]:
        bp, n_ok = best_row_permutation(c.A, c.B, ref, c.names)
        tag = "engine.toml" if c is recon else f"S {c.S:.3f}"
        if bp is None:
            print(f"   {tag}: no admissible order")
        else:
            print(f"   {tag}: {n_ok} of 5040 orders admissible; best "
                  + "".join(str(p + 1) for p in bp.perm) + f": S {bp.S:.3f}, pole "
                  f"{bp.mode.pole:.1f}")

    print("\n== 6. Exact branch-and-bound over all sign and digit readings (no limit on "
          "departures) ==")
    perms = extraction_perms()
    print("(a) readings with every gain within a factor F of the CLM's, in the print's row "
          f"order and in the {len(perms) - 1} swapped/shifted orders (B in place); admissible "
          "as they stand or with rows and B moved together:")
    for F in (2.0, 3.0):
        for label, names in orders:
            found, adm, best, nodes, t1 = {}, {}, {}, 0, time.perf_counter()
            for perm in perms:
                lo, hi = target_box(ref, names, F)
                r = branch_and_bound(space, ref, names, lo, hi, perm=perm)
                key = "print" if perm == perms[0] else "moved"
                nodes += r.nodes
                found[key] = found.get(key, 0) + len(r.leaves)
                for x in r.leaves:
                    c = evaluate(x[2], x[3], ref, names, label)
                    if not c.mode.ok:  # rows and B moved together: same gains
                        c = best_row_permutation(c.A, c.B, ref, names)[0] or c
                    if c.mode.ok:
                        adm[key] = adm.get(key, 0) + 1
                        best[key] = min(best.get(key, np.inf), c.S)
            print(f"   F={F:g} {label:<33} print order: {found.get('print', 0):3d} readings "
                  f"({adm.get('print', 0)} admissible, best S {best.get('print', np.nan):.3f});"
                  f" swapped/shifted: {found.get('moved', 0):3d} ({adm.get('moved', 0)} "
                  f"admissible, best S {best.get('moved', np.nan):.3f}); {nodes} nodes, "
                  f"{time.perf_counter() - t1:.1f} s")
    print(f"(b) readings with S <= {half:.3f} (half of engine.toml's): the 7 gain terms sum to "
          f"<= {8 * half:.3f}; gains within +-{args.G:g} % per 1 % fuel:")
    for label, names in orders:
        for perm in (perms if args.full else perms[:1]):
            cert = certify(space, ref, names, 8 * half, G=args.G, perm=perm)
            rows = "print" if perm == perms[0] else "".join(str(p + 1) for p in perm)
            evs = [evaluate(x[2], x[3], ref, names, label) for x in cert.leaves]
            adm = sorted((c for c in evs if c.mode.ok), key=lambda c: c.S)
            # an inadmissible one may become admissible with its rows moved together with B
            moved = []
            for c in evs:
                if not c.mode.ok:
                    bp, _ = best_row_permutation(c.A, c.B, ref, names)
                    if bp is not None:
                        moved.append(bp)
            moved.sort(key=lambda c: c.S)
            print(f"   {label:<33} rows {rows}: {cert.cases} cases, {cert.nodes} nodes, "
                  f"{cert.seconds:.1f} s -> {len(cert.leaves)} readings, {len(adm)} "
                  f"admissible, {len(moved)} more with rows and B moved together"
                  f"{'' if cert.complete else ' (INCOMPLETE)'}", flush=True)
            for c in (adm + moved)[:2]:
                plaus = (c.gains > 0).all() and (sym_rel(c.gains[[1, 3]],
                                                         target(ref)[[1, 3]]) <= 0.5).all()
                print(f"        S {c.S:.3f} gains {_fmt(c.gains)} pole {c.mode.pole:.1f}"
                      f"{' plausible' if plaus else ' NOT plausible'}")
    print("\n== 7. Sensitivity, outside what the print admits: one entry of A or B x 10 or "
          "x 0.1, on every reading with <= 2 lost '-' (text state order) ==")
    t1 = time.perf_counter()
    shifted = decimal_shift_search(space, ref, max_flips=2)
    print(f"{time.perf_counter() - t1:.1f} s")
    print_candidates("best readings with one decimal shift:", shifted, ref, recon)
    print(f"\ntotal {time.perf_counter() - t_start:.1f} s")
    return 0


def target_box(ref: Reference, names: tuple[str, ...], F: float) -> tuple[np.ndarray, np.ndarray]:
    t = np.array([ref.gain[n] for n in names])
    return t / F, t * F


if __name__ == "__main__":
    raise SystemExit(main())
