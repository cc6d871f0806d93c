"""``turbojet linearize``: linear models of the component-level model at steady states.

    turbojet linearize --plant-model clm --rpm 27000 --out DIR      -> DIR/linear.toml
    turbojet linearize --plant-model clm --grid 19000:29000:500 --out DIR
                                                        -> DIR/linear_19000.toml, ...

Each file has exactly the schema and units of ``turbojet_shared/data/engine.toml`` (A, B, C, D,
x0, u0, names, fuel limits), from the CLM's numerical Jacobians at the steady state of that
speed (paper Sec. 2.3: the linear model is the CLM's Jacobian at an operating point), so any
of them can be given wherever an engine model file is taken (``--plant-model FILE``, the ECU's
``model_path``). With one speed the model is printed beside the shipped reconstruction: the
steady-state gain of each state and output per g/s and per 1 % fuel, and the eigenvalues.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from turbojet_shared.cliargs import positive_float_arg

__all__ = ["add_parser", "comparison_table", "engine_file_dict", "health_sensitivity",
           "parse_grid"]


def parse_grid(text: str) -> list[float]:
    """``R1:R2:STEP`` -> [R1, R1 + STEP, ..., R2] (R2 included when on the grid)."""
    try:
        r1, r2, step = (float(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--grid wants R1:R2:STEP (rpm), got {text!r}") from None
    if not (step > 0 and r2 >= r1 > 0) or not all(np.isfinite([r1, r2, step])):
        raise argparse.ArgumentTypeError(f"--grid wants 0 < R1 <= R2 and STEP > 0, got {text!r}")
    n = int(np.floor((r2 - r1) / step + 1e-9)) + 1
    if n > 1000:
        raise argparse.ArgumentTypeError(f"--grid {text} has {n} speeds; at most 1000")
    return [r1 + i * step for i in range(n)]


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "linearize",
        help="linear models (engine.toml schema) of the component-level model at steady states",
        description=__doc__.split("\n\n")[2],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--plant-model", choices=("clm", "clm-physical"), default="clm",
                   help="the nonlinear model to linearize")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--rpm", type=positive_float_arg,
                       help="one steady state: writes DIR/linear.toml")
    where.add_argument("--grid", type=parse_grid, metavar="R1:R2:STEP",
                       help="one file per speed: DIR/linear_<rpm>.toml")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--ratios", type=parse_ratios, default="0.15:3.0:0.05", metavar="Q1:Q2:STEP",
                   help="with --grid: fuel ratios u / u_ss of the quasi-steady table "
                   "DIR/quasi_steady.toml (the ECU's on-board model)")
    p.set_defaults(func=run)


def parse_ratios(text: str) -> list[float]:
    """``Q1:Q2:STEP`` of fuel ratios (> 0)."""
    try:
        q1, q2, step = (float(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--ratios wants Q1:Q2:STEP, got {text!r}") from None
    if not (0 < q1 < q2 and step > 0) or (q2 - q1) / step > 500:
        raise argparse.ArgumentTypeError(f"--ratios wants 0 < Q1 < Q2, 0 < STEP, got {text!r}")
    n = int(np.floor((q2 - q1) / step + 1e-9)) + 1
    return [round(q1 + i * step, 10) for i in range(n)]


def quasi_steady_table(clm, speeds: list[float], ratios: list[float]) -> dict:
    """The on-board model's table (``turbojet_shared.envelope.QuasiSteadyTable``): at each grid
    speed and fuel ratio the CLM's quasi-steady gas path and rotor acceleration. Where the gas
    path has no solution (flameout, beyond surge) the nearest solved ratio's values are
    extended linearly in the ratio, and the point is counted in the description."""
    from plant_sim.clm import ClmError

    u_ss, ndot, gas, km, far, missing = [], [], [], [], [], 0
    for rpm in speeds:
        st0, u0, _out0 = clm.trim(rpm)
        u_ss.append(float(u0))
        row_n = np.full(len(ratios), np.nan)
        row_g = np.full((len(ratios), 6), np.nan)
        row_k = np.full(len(ratios), np.nan)
        row_f = np.full(len(ratios), np.nan)
        for j, q in enumerate(ratios):
            try:
                _, out = clm.gas_path(st0, q * u0)
            except ClmError:
                continue
            if out.converged:
                row_n[j], row_g[j] = out.rpm_rate, out.x[1:]
                row_k[j], row_f[j] = out.surge_margin, out.fuel_air_ratio
        ok = np.flatnonzero(np.isfinite(row_n))
        if ok.size < 2:
            raise ValueError(f"quasi-steady table: fewer than two solved fuel ratios at {rpm:g} rpm")
        missing += len(ratios) - ok.size
        q = np.asarray(ratios)
        for col in [row_n, *row_g.T, row_k, row_f]:  # linear extension beyond the solved range
            bad = ~np.isfinite(col)
            if bad.any():
                lo, hi = ok[:2], ok[-2:]
                for idx in np.flatnonzero(bad):
                    a, b = (lo if idx < ok[0] else hi)
                    col[idx] = col[a] + (col[b] - col[a]) * (q[idx] - q[a]) / (q[b] - q[a])
        ndot.append(row_n.tolist())
        gas.append(row_g.tolist())
        km.append(row_k.tolist())
        far.append(row_f.tolist())
    return {
        "description": ("quasi-steady gas path [P2, T2, P3, T3, P4, T4] and rotor acceleration "
                        "(rpm/s) of the CLM at (rpm, ratio * u_ss); turbojet linearize --grid; "
                        f"{missing} unsolved points extended linearly in the ratio"),
        "rpm": [float(r) for r in speeds], "u_ss": u_ss, "ratio": [float(q) for q in ratios],
        "ndot": ndot, "gas": gas, "surge_margin": km, "fuel_air_ratio": far,
    }


#: The step of the health sensitivities' central differences (2 %: the wear they are for),
#: and the fuel ratios u / u_ss they are tabulated at (the gas path's response to health
#: changes with the fuel: at an acceleration's 1.5-2 x u_ss a worn compressor's T2 is not what
#: it is on the operating line).
HEALTH_STEP = 0.02
HEALTH_RATIOS = (0.3, 0.5, 0.7, 0.85, 1.0, 1.15, 1.3, 1.5, 1.75, 2.0, 2.25, 2.5, 2.75, 3.0)
#: the pairs of health parameters (indices) whose mixed derivatives are tabulated
HEALTH_PAIRS = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))


def health_sensitivity(clm, speeds: list[float],
                       ratios: tuple[float, ...] = HEALTH_RATIOS) -> dict:
    """The on-board model's sensitivities to component health (``turbojet_shared.envelope.
    HealthSensitivity``, docs/fd.md "Component health"), by central differences of
    +-``HEALTH_STEP`` on each health parameter of the CLM (:meth:`~plant_sim.clm.
    ComponentLevelModel.set_health`):

    * ``state`` (speeds x ratios x 7 x 4): d[dN/dt (rpm/s), P2, T2, P3, T3, P4, T4] / dh at
      the speed and the fuel ratio * u_ss (the quasi-steady gas path and the rotor at constant
      N and u) -- what the prediction of a filter moves by -- and ``state2`` the second
      derivatives d2/dh2, parameter by parameter, and ``cross`` the mixed ones d2/dh_a dh_b of
      ``HEALTH_PAIRS`` (at 2-3 % of wear the first-order model misses 0.1-0.3 % of T4, as
      much as the bias the GLR calls a fault; without the mixed terms a worn compressor and
      turbine together still did); a ratio whose gas path has no solution takes the nearest
      solved ratio's values;
    * ``steady`` (speeds x 4 x 4): d[P2, T2, P4, T4] / dh of the steady state at the speed
      (the fuel trimmed again) -- what the gas-path sensors show of a worn engine held there.
    """
    from turbojet_shared.scenario import HEALTH_PARAMS

    gas_sensors = [1, 2, 5, 6]
    d = HEALTH_STEP
    state, state2, cross, steady, u_ss = [], [], [], [], []

    def q_of(st0, u):
        _, out = clm.gas_path(st0, u)
        return (np.concatenate([[out.rpm_rate], out.x[1:]]) if out.converged
                else np.full(7, np.nan))

    for rpm in speeds:
        clm.set_health()
        st0, u0, _ = clm.trim(rpm)
        u_ss.append(float(u0))
        s_n = np.full((len(ratios), 7, len(HEALTH_PARAMS)), np.nan)
        s2_n = np.full_like(s_n, np.nan)
        x_n = np.full((len(ratios), 7, len(HEALTH_PAIRS)), np.nan)
        for j, r in enumerate(ratios):
            clm.set_health()
            q0 = q_of(st0, r * u0)
            for c, name in enumerate(HEALTH_PARAMS):
                clm.set_health(**{name: d})
                qp = q_of(st0, r * u0)
                clm.set_health(**{name: -d})
                qm = q_of(st0, r * u0)
                s_n[j, :, c] = (qp - qm) / (2.0 * d)
                s2_n[j, :, c] = (qp + qm - 2.0 * q0) / (d * d)
            for c, (a, b) in enumerate(HEALTH_PAIRS):  # mixed: the four-point stencil
                corners = []
                for sa, sb in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
                    clm.set_health(**{HEALTH_PARAMS[a]: sa * d, HEALTH_PARAMS[b]: sb * d})
                    corners.append(q_of(st0, r * u0))
                x_n[j, :, c] = (corners[0] - corners[1] - corners[2] + corners[3]) / (4 * d * d)
        ok = [j for j in range(len(ratios)) if np.all(np.isfinite(s_n[j]))
              and np.all(np.isfinite(s2_n[j])) and np.all(np.isfinite(x_n[j]))]
        if not ok:
            raise ValueError(f"health sensitivity: no solved fuel ratio at {rpm:g} rpm")
        for j in range(len(ratios)):
            if j not in ok:
                near = min(ok, key=lambda i: abs(i - j))
                s_n[j], s2_n[j], x_n[j] = s_n[near], s2_n[near], x_n[near]
        g_cols = []
        for name in HEALTH_PARAMS:
            ss = []
            for sign in (1.0, -1.0):
                clm.set_health(**{name: sign * d})
                ss.append(np.asarray(clm.trim(rpm)[2].x)[gas_sensors])
            g_cols.append((ss[0] - ss[1]) / (2.0 * d))
        state.append(s_n.tolist())
        state2.append(s2_n.tolist())
        cross.append(x_n.tolist())
        steady.append(np.array(g_cols).T.tolist())
    clm.set_health()
    return {
        "description": ("sensitivities of the CLM to component health (etac, flowc, etat, flowt: "
                        "fractional map scalars), central differences of +-"
                        f"{HEALTH_STEP:g}; state (state2): d (d2) [dN/dt, P2, T2, P3, T3, P4, "
                        "T4]/dh (/dh2) at (rpm, ratio * u_ss); steady: d[P2, T2, P4, T4]/dh of "
                        "the steady state at the speed; turbojet linearize --grid"),
        "params": list(HEALTH_PARAMS), "rpm": [float(r) for r in speeds], "u_ss": u_ss,
        "ratio": [float(r) for r in ratios], "state": state, "state2": state2,
        "cross": cross, "steady": steady,
    }


def engine_file_dict(lp, name: str, fuel: dict) -> dict:
    """A linear point of the CLM as an engine-model file (engine.toml's schema exactly)."""
    from turbojet_shared.model import SENSORS, STATES

    return {
        "name": name,
        "description": (f"CLM linearization at {lp.x0[0]:.0f} rpm steady state "
                        f"(u0 = {lp.u0:.3f} g/s, surge margin K_p = {lp.surge_margin:.4f}, "
                        f"thrust {lp.thrust_N:.0f} N); turbojet linearize"),
        "state_names": list(STATES),
        "state_units": ["rpm", "hPa", "degC", "hPa", "degC", "hPa", "degC"],
        "output_names": list(SENSORS),
        "input_name": "fuel",
        "input_unit": "g/s",
        "x0": [float(v) for v in lp.x0],
        "u0": float(lp.u0),
        "A": [[float(v) for v in row] for row in np.asarray(lp.A)],
        "B": [float(v) for v in np.asarray(lp.B).ravel()],
        "C": [[float(v) for v in row] for row in np.asarray(lp.C)],
        "D": [float(v) for v in np.asarray(lp.D).ravel()],
        "fuel": fuel,
    }


def comparison_table(clm_model, shipped) -> str:
    """Steady-state gains and eigenvalues of two ContinuousModels side by side."""
    from turbojet_shared.model import SENSORS, STATES

    lines = [f"{'':<8}{'CLM':>26}{'reconstructed (engine.toml)':>34}",
             f"{'gain':<8}{'per g/s':>12}{'% per 1 % fuel':>16}{'per g/s':>16}{'% per 1 % fuel':>18}"]
    for label, names, g_clm, g_rec, base_clm, base_rec in (
        ("states", STATES, clm_model.state_dc_gain(), shipped.state_dc_gain(),
         clm_model.x0, shipped.x0),
        ("outputs", SENSORS, clm_model.dc_gain(), shipped.dc_gain(), clm_model.y0, shipped.y0),
    ):
        lines.append(f"-- {label}")
        temps = {"T2", "T3", "T4"}
        for i, nm in enumerate(names):
            # temperatures in kelvin for the relative figure (degC would exaggerate it)
            kc = 273.15 if nm in temps else 0.0
            rc = g_clm[i] * clm_model.u0 / (base_clm[i] + kc)  # (dx/x) / (du/u), in %/%
            rr = g_rec[i] * shipped.u0 / (base_rec[i] + kc)
            lines.append(f"{nm:<8}{g_clm[i]:>12.4g}{rc:>16.3f}{g_rec[i]:>16.4g}{rr:>18.3f}")
    ev_c = np.sort_complex(np.linalg.eigvals(clm_model.A))
    ev_r = np.sort_complex(np.linalg.eigvals(shipped.A))
    lines.append("-- eigenvalues (rad/s), slowest last")
    for a, b in zip(ev_c[::-1], ev_r[::-1]):
        lines.append(f"{'':<8}{_c(a):>26}{_c(b):>34}")
    lines.append("(relative gains of temperatures in kelvin)")
    return "\n".join(lines)


def _c(z: complex) -> str:
    return f"{z.real:.4g}" if abs(z.imag) < 1e-9 else f"{z.real:.4g}{z.imag:+.4g}j"


def run(args: argparse.Namespace) -> int:
    import tomli_w

    from plant_sim.build import CLM_ROTORS
    from plant_sim.clm import ClmError, load_clm
    from turbojet_shared.model import ModelError, load_engine_data, load_model

    clm = load_clm(rotor=CLM_ROTORS[args.plant_model])
    data = load_engine_data()
    fuel = data.fuel.model_dump()
    speeds = [args.rpm] if args.rpm is not None else args.grid
    args.out.mkdir(parents=True, exist_ok=True)
    written = []
    for rpm in speeds:
        try:
            lp = clm.linearize(rpm)
        except ClmError as exc:
            raise ModelError(f"cannot linearize the CLM at {rpm:g} rpm: {exc}") from None
        name = f"clm-{rpm:.0f}rpm"
        path = args.out / ("linear.toml" if args.rpm is not None else f"linear_{rpm:.0f}.toml")
        body = engine_file_dict(lp, name, fuel)
        path.write_text("# Linear model of the component-level model (plant_sim/clm.py) at a steady\n"
                        "# state; schema and units of turbojet_shared/data/engine.toml.\n"
                        + tomli_w.dumps(body))
        load_model(path)  # the file must read back under the engine-model schema
        written.append(path)
    if args.grid is not None:
        table = args.out / "quasi_steady.toml"
        table.write_text("# On-board engine model of the ECU (turbojet_shared/envelope.py)\n"
                         + tomli_w.dumps(quasi_steady_table(clm, speeds, args.ratios)))
        written.append(table)
        sens = args.out / "health.toml"
        sens.write_text("# The on-board model's sensitivity to component health "
                        "(turbojet_shared/envelope.py)\n"
                        + tomli_w.dumps(health_sensitivity(clm, speeds[::2])))
        written.append(sens)
    if args.grid is not None and args.plant_model == "clm-physical":
        print("note: the ECU's design values for this rotor (its SMC reaching rate and PI "
              "gains) are not written here: copy turbojet_shared/data/envelope-physical/"
              "design.toml into the folder, or the ECU runs the light rotor's (which chatter "
              "on this one; docs/ftc.md \"The physical rotor\")")
    if args.rpm is not None:
        print(comparison_table(load_model(written[0]), load_model()))
    for p in written:
        print(f"written {p}")
    return 0
