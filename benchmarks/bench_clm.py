"""Benchmark of the component-level model (plant_sim/clm.py) on this machine.

Prints (asserts nothing; timing is never a test):

1. the calibration: printed operating point vs trim(27 000 rpm), derived design quantities;
2. step() timing, min/p50/p99/max in microseconds, over many steps sweeping the envelope;
3. the CLM linearisation at 27 000 rpm beside engine.toml's reconstructed model: steady-state
   gain per g/s and in % per 1 % fuel for every state and output, and both eigenvalue sets;
4. the envelope table 19 000 ... 29 000 rpm.

    python benchmarks/bench_clm.py [--steps 6000] [--engine path/to/engine.toml] [--markdown]
"""

from __future__ import annotations

import argparse
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from plant_sim.clm import OUTPUT_STATES, STATE_NAMES, load_clm

K0 = 273.15
TEMPS = (2, 4, 6)
ENGINE_CANDIDATES = ("turbojet_shared/data/engine.toml", "turbojet/data/engine.toml")


def kelvin(x: np.ndarray) -> np.ndarray:
    y = np.array(x, dtype=float)
    y[list(TEMPS)] += K0
    return y


def find_engine(arg: str | None) -> Path | None:
    if arg:
        return Path(arg)
    for c in ENGINE_CANDIDATES:
        if (ROOT / c).is_file():
            return ROOT / c
    return None


def fmt_ev(ev: np.ndarray) -> str:
    out = []
    for e in ev:
        if abs(e.imag) < 1e-9:
            out.append(f"{e.real:.1f}")
        elif e.imag > 0:
            out.append(f"{e.real:.1f}±{e.imag:.1f}j")
    return ", ".join(out)


def table(rows: list[list[str]], head: list[str], md: bool) -> str:
    if md:
        lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        return "\n".join(lines)
    w = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(head)]
    lines = ["  ".join(h.rjust(w[i]) for i, h in enumerate(head))]
    lines += ["  ".join(c.rjust(w[i]) for i, c in enumerate(r)) for r in rows]
    return "\n".join(lines)


def calibration(clm, md: bool) -> None:
    _, fuel, out = clm.trim(27000.0)
    printed = clm.design_x
    rows = []
    for i, name in enumerate(STATE_NAMES):
        rel_c = (out.x[i] - printed[i]) / printed[i] * 100.0
        rel_k = (kelvin(out.x)[i] - kelvin(printed)[i]) / kelvin(printed)[i] * 100.0
        rows.append([name, f"{printed[i]:.1f}", f"{out.x[i]:.3f}", f"{rel_c:+.2e}",
                     f"{rel_k:+.2e}" if i in TEMPS else "-"])
    rows.append(["fuel g/s", f"{clm.cfg.design.fuel_gps:.1f}", f"{fuel:.4f}",
                 f"{(fuel / clm.cfg.design.fuel_gps - 1) * 100:+.2e}", "-"])
    print("## Calibration: printed operating point vs trim(27000)\n")
    print(table(rows, ["state", "printed", "CLM", "err % (as printed)", "err % (K)"], md))
    print(f"\nair flow {out.air_flow:.3f} kg/s, fuel-air ratio {out.fuel_air_ratio:.5f}, "
          f"thrust {out.thrust_N:.0f} N, TSFC {fuel * 3.6 / out.thrust_N:.4f} kg/(N h), "
          f"surge margin K_p {out.surge_margin:.3f} ({out.surge_margin_pct:.1f} %)")
    print(f"compressor PR {clm.design_pr:.3f}, eta isentropic {clm.design_eta_c_isentropic:.4f}"
          f" / polytropic {clm.design_eta_c:.4f}, power {clm.design_power_c / 1e3:.1f} kW")
    print(f"turbine ER {clm.design_er:.4f}, eta isentropic {clm.design_eta_t_isentropic:.4f} / "
          f"polytropic {clm.design_eta_t:.4f}, power {clm.design_power_t / 1e3:.1f} kW; "
          f"mechanical efficiency {clm.eta_m:.4f}")
    print(f"burner loss {(1 - printed[3] / printed[1]) * 100:.2f} %, eta_b "
          f"{out.burner_efficiency:.3f}; nozzle area {clm.nozzle_area * 1e4:.1f} cm^2; "
          f"map scale factors: PR-1 {clm.s_pr:.4f}, flow {clm.s_w:.4f}, eta_c "
          f"{clm.s_eta_c:.4f}, turbine flow {clm.s_flow_t:.3e}, eta_t {clm.s_eta_t:.4f}\n")


def timing(clm, n_steps: int) -> None:
    """Closed-loop-like fuel profile sweeping 19 000 ... 29 000 rpm with steps and ramps."""
    lo, hi = clm.trim(19000.0)[1], clm.trim(29000.0)[1]
    s = clm.trim(27000.0)[0]
    ts = np.empty(n_steps)
    rpm = np.empty(n_steps)
    iters = np.empty(n_steps)
    bad = 0
    for k in range(n_steps):
        phase = (k // 500) % 4
        base = (lo, hi, 0.5 * (lo + hi), hi)[phase]
        fuel = base * (1.0 + 0.03 * np.sin(0.07 * k))
        t0 = time.perf_counter_ns()
        s, o = clm.step(s, fuel, 0.01)
        ts[k] = (time.perf_counter_ns() - t0) * 1e-3
        rpm[k] = s.rpm
        iters[k] = o.iterations
        bad += not o.converged
    print(f"## step() timing over {n_steps} steps (dt 0.01 s, {rpm.min():.0f}-{rpm.max():.0f} "
          f"rpm)\n")
    print(f"min {ts.min():.0f} us, p50 {np.percentile(ts, 50):.0f} us, p99 "
          f"{np.percentile(ts, 99):.0f} us, max {ts.max():.0f} us; Newton corrections per step "
          f"mean {iters.mean():.1f}, max {iters.max():.0f}; not converged: {bad}")
    t0 = time.perf_counter()
    for r in (19000.0, 23000.0, 27000.0):
        clm.trim(r)
    t_trim = (time.perf_counter() - t0) / 3
    t0 = time.perf_counter()
    clm.linearize(27000.0)
    print(f"trim {t_trim * 1e3:.1f} ms, linearize {(time.perf_counter() - t0) * 1e3:.1f} ms\n")


def comparison(clm, engine: Path | None, md: bool) -> None:
    lp = clm.linearize(27000.0)
    g = lp.state_gain()
    xk = kelvin(lp.x0)
    pct = g * lp.u0 / xk * 100.0 / 100.0  # % per 1 % fuel (temperatures in K)
    ref = None
    if engine is not None and engine.is_file():
        e = tomllib.loads(engine.read_text())
        a, b = np.array(e["A"], float), np.array(e["B"], float)
        c, d = np.array(e["C"], float), np.array(e["D"], float)
        ref = {"x0": np.array(e["x0"], float), "u0": float(e["u0"]),
               "g": -np.linalg.solve(a, b), "ev": np.linalg.eigvals(a), "c": c, "d": d}
    print(f"## Linearisation at 27000 rpm: CLM vs {engine.relative_to(ROOT) if ref else '-'}\n")
    rows = []
    for i, name in enumerate(STATE_NAMES):
        r = [name, f"{g[i]:.4g}", f"{pct[i]:.3f}"]
        if ref:
            rg = ref["g"][i]
            r += [f"{rg:.4g}", f"{rg * ref['u0'] / kelvin(ref['x0'])[i]:.3f}"]
        rows.append(r)
    head = ["state", "CLM /(g/s)", "CLM %/%"] + (["rec. /(g/s)", "rec. %/%"] if ref else [])
    print("States, steady-state gain -A^-1 B (temperatures: per K, % of the absolute K):")
    print(table(rows, head, md))
    og = lp.output_gain()
    rows = []
    for i, j in enumerate(OUTPUT_STATES):
        r = [STATE_NAMES[j], f"{og[i]:.4g}", f"{og[i] * lp.u0 / xk[j]:.3f}"]
        if ref:
            ry = ref["c"] @ ref["g"] + ref["d"]
            r += [f"{ry[i]:.4g}", f"{ry[i] * ref['u0'] / kelvin(ref['x0'])[j]:.3f}"]
        rows.append(r)
    print("\nOutputs, C(-A^-1 B) + D:")
    print(table(rows, head, md))
    ev = lp.poles()
    print(f"\nCLM eigenvalues (rad/s): {fmt_ev(ev)}")
    if ref:
        rev = ref["ev"][np.argsort(ref["ev"].real)]
        print(f"reconstructed eigenvalues (rad/s): {fmt_ev(rev)}")
    # the rotor pole of the quasi-steady (reduced) model the stepper integrates
    _, fuel, _ = clm.trim(27000.0)
    dn = 10.0
    up = clm.gas_path(clm.state_at(27000.0 + dn), fuel)[1].rpm_rate
    dw = clm.gas_path(clm.state_at(27000.0 - dn), fuel)[1].rpm_rate
    print(f"rotor pole of the quasi-steady reduced model: {(up - dw) / (2 * dn):.2f} rad/s; "
          f"surge margin {lp.surge_margin:.3f}, thrust {lp.thrust_N:.0f} N\n")


def envelope(clm, md: bool) -> None:
    rows = []
    for rpm in range(19000, 29001, 2000):
        _, fuel, o = clm.trim(float(rpm))
        pole = clm.linearize(float(rpm)).rotor_pole()
        x = o.x
        rows.append([f"{rpm}", f"{fuel:.1f}", f"{x[1]:.0f}", f"{x[2]:.1f}", f"{x[3]:.0f}",
                     f"{x[4]:.1f}", f"{x[5]:.0f}", f"{x[6]:.1f}", f"{o.air_flow:.3f}",
                     f"{o.surge_margin:.3f}", f"{o.thrust_N:.0f}", f"{pole:.2f}"])
    print("## Envelope (steady states)\n")
    print(table(rows, ["rpm", "fuel g/s", "P2 hPa", "T2 C", "P3 hPa", "T3 C", "P4 hPa", "T4 C",
                       "air kg/s", "K_p", "thrust N", "rotor pole 1/s"], md))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=6000)
    ap.add_argument("--engine", default=None, help="engine.toml of the reconstructed model")
    ap.add_argument("--markdown", action="store_true", help="tables as Markdown")
    args = ap.parse_args()
    t0 = time.perf_counter()
    clm = load_clm()
    print(f"load_clm (calibration + operating line): {(time.perf_counter() - t0) * 1e3:.0f} ms\n")
    calibration(clm, args.markdown)
    timing(clm, args.steps)
    comparison(clm, find_engine(args.engine), args.markdown)
    envelope(clm, args.markdown)


if __name__ == "__main__":
    main()
