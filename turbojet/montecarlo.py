"""Monte Carlo of Table 1: J_est (paper Eq. 65) of GLR and PAM, mean and std over runs.

J_est is taken as the *root* of the mean squared error (the print's Eq. 65 is garbled; the
Table's values are of the size of the sensors' noise in their physical units, which fits an
RMSE): for sensor S in its own ``paper-sensor-S`` scenario,

    J_est(S) = sqrt(mean_k (bias_true_S[k] - bias_hat_S[k])^2) * y0_S   (k from the first onset)

in the sensor's unit (rpm, hPa, degC). CFI (controlled fuel input) is our reading of the
Table's last column: the RMS difference between the fuel command of ``paper-sensor-RPM`` and
that of the same scenario without its faults and with the same seed, in kg/s (the paper's PI
gains are per kg/s), i.e. how well the RPM-sensor reconstruction keeps the fuel what it would
have been.

With a scenario given (``turbojet montecarlo --scenario S``) the channels are the sensors that
S biases, each evaluated on S, and CFI compares S with its fault-free copy.
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace

import numpy as np
from tqdm import tqdm

from ecu.config import EcuConfig
from plant_sim.build import DEFAULT_PLANT, PlantOptions
from turbojet.runs import offline_run
from turbojet_shared.model import SENSORS, load_model
from turbojet_shared.scenario import Scenario, load_scenario

__all__ = ["PAPER_TABLE1", "cfi", "j_est", "j_est_batch", "j_est_channels", "j_est_one",
           "monte_carlo"]

#: Han (2023) Table 1: mean (std) over 50 runs.
PAPER_TABLE1 = {
    "glr": {"RPM": (2.757, 0.299), "P2": (0.593, 0.061), "T2": (0.036, 0.004),
            "P4": (0.290, 0.023), "T4": (0.413, 0.017), "CFI": (7.1e-5, 3.6e-6)},
    "pam": {"RPM": (3.963, 0.265), "P2": (0.846, 0.054), "T2": (0.051, 0.003),
            "P4": (0.403, 0.022), "T4": (0.545, 0.024), "CFI": (9.6e-5, 4.3e-6)},
}
CHANNELS = (*SENSORS, "CFI")


@dataclass(frozen=True)
class Job:
    method: str
    channel: str
    seed: int
    config: EcuConfig
    scenario: Scenario | None = None  # None: the channel's paper scenario
    plant: PlantOptions = DEFAULT_PLANT
    seeds: tuple[int, ...] = ()  # a batch: these seeds at once (empty: ``seed`` alone)
    #: channels computed from the same runs (one scenario: ``paper-sensor-RPM`` gives RPM and
    #: CFI; a given scenario all its channels); empty: ``channel`` alone
    channels: tuple[str, ...] = ()


def _paper_scenario(channel: str) -> Scenario:
    return load_scenario("paper-sensor-RPM" if channel == "CFI" else f"paper-sensor-{channel}")


def j_est(cols: dict[str, np.ndarray], sensor: str, method: str, t0: float,
          y0: np.ndarray) -> float:
    """J_est of one sensor in one run's columns (see module docstring), in its unit; ``y0``:
    the design model's nominal outputs (the scale of "fraction of nominal")."""
    w = cols["t"] >= t0
    err = cols[f"bias_true_{sensor}"][w] - cols[f"bias_hat_{method}_{sensor}"][w]
    return float(np.sqrt(np.mean(err**2)) * y0[SENSORS.index(sensor)])


def cfi(faulty: dict[str, np.ndarray], clean: dict[str, np.ndarray], t0: float) -> float:
    """CFI of a faulty run against its fault-free twin (module docstring), kg/s."""
    w = faulty["t"] >= t0
    d = (faulty["fuel_cmd"][w] - clean["fuel_cmd"][w]) / 1000.0
    return float(np.sqrt(np.mean(d**2)))


def j_est_one(job: Job) -> float:
    """J_est of one run (see module docstring)."""
    return j_est_batch(Job(job.method, job.channel, job.seed, job.config, job.scenario,
                           job.plant))[0]


def j_est_batch(job: Job) -> list[float]:
    """J_est of the job's runs: ``seed`` alone through the one-run core, or ``seeds`` at once
    through the batched core (:func:`turbojet.runs.offline_runs`); equal to 1e-12."""
    return j_est_channels(replace(job, channels=(job.channel,)))[job.channel]


def j_est_channels(job: Job) -> dict[str, list[float]]:
    """J_est of each of ``job.channels`` for the job's runs, all from one set of runs of their
    common scenario (and, for CFI, its fault-free twins)."""
    from turbojet.runs import offline_runs

    cfg = job.config.model_copy(update={"sensor_fd": job.method})
    scenarios = {_scenario_of(job, ch).name for ch in job.channels}
    if len(scenarios) != 1:
        raise ValueError(f"channels {job.channels} are not computed on one scenario")
    sc = _scenario_of(job, job.channels[0])
    t0 = min(f.onset_s for f in sc.faults)
    seeds = list(job.seeds) or [job.seed]

    def runs(scenario: Scenario) -> list[dict[str, np.ndarray]]:
        if not job.seeds:
            return [offline_run(scenario, cfg, seed=job.seed, plant=job.plant)]
        return offline_runs([scenario] * len(seeds), cfg, seeds=seeds, plant=job.plant)

    faulty = runs(sc)
    out: dict[str, list[float]] = {}
    y0 = load_model(cfg.model_path).y0
    for ch in job.channels:
        if ch == "CFI":
            clean = runs(sc.model_copy(update={"faults": []}))
            out[ch] = [cfi(f, c, t0) for f, c in zip(faulty, clean)]
        else:
            out[ch] = [j_est(f, ch, job.method, t0, y0) for f in faulty]
    return out


def _scenario_of(job: Job, channel: str) -> Scenario:
    return job.scenario or _paper_scenario(channel)


def channels_of(scenario: Scenario) -> tuple[str, ...]:
    """The J_est channels of a scenario: the sensors it biases, then CFI."""
    biased = {f.target for f in scenario.faults if f.target != "actuator"}
    if not biased:
        raise ValueError(
            f"scenario {scenario.name!r} biases no sensor: J_est needs a sensor fault"
        )
    return (*(s for s in SENSORS if s in biased), "CFI")


def monte_carlo(
    runs: int,
    config: EcuConfig,
    *,
    base_seed: int = 1,
    workers: int = 2,
    progress: bool = True,
    scenario: Scenario | None = None,
    plant: PlantOptions = DEFAULT_PLANT,
    batch: int = 1,
) -> dict:
    """``{"J_est": {method: {channel: {"mean", "std"}}}, "runs": runs}``; the paper's channels
    on their paper scenarios, or ``scenario``'s biased sensors on ``scenario``. ``batch`` > 1:
    that many seeds of a channel at once through the batched core (the paper's design model
    only), with the same results."""
    if batch < 1:
        raise ValueError(f"batch must be at least 1, got {batch}")
    if batch > 1 and config.resolved().ecu_model != "paper":
        raise ValueError("--batch > 1 runs the paper's design model only (--ecu-model paper); "
                         "the envelope ECU runs one run at a time (--batch 1)")
    channels = CHANNELS if scenario is None else channels_of(scenario)
    # the channels of one scenario come from the same runs (RPM and CFI: paper-sensor-RPM)
    groups: dict[str, list[str]] = {}
    for ch in channels:
        groups.setdefault(scenario.name if scenario else _paper_scenario(ch).name, []).append(ch)
    seeds = [base_seed + r for r in range(runs)]
    if batch == 1:
        jobs = [Job(m, chs[0], s, config, scenario, plant, channels=tuple(chs))
                for m in ("glr", "pam") for chs in groups.values() for s in seeds]
    else:
        jobs = [Job(m, chs[0], seeds[i], config, scenario, plant, tuple(seeds[i:i + batch]),
                    tuple(chs))
                for m in ("glr", "pam") for chs in groups.values() for i in range(0, runs, batch)]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        it = pool.map(j_est_channels, jobs, chunksize=2 if batch == 1 else 1)
        values = list(tqdm(it, total=len(jobs), disable=not progress, desc="monte carlo"))
    out: dict = {"J_est": {"glr": {}, "pam": {}}, "runs": runs, "base_seed": base_seed,
                 "scenario": "paper-sensor-<S>" if scenario is None else scenario.name,
                 "controller": config.controller, "ftc": config.ftc,
                 "plant": plant.model_dump(), "batch": batch,
                 "definition": "RMSE over t >= first onset; sensors in their units, CFI in kg/s"}
    collected: dict[str, dict[str, list[float]]] = {"glr": {}, "pam": {}}
    for job, by_channel in zip(jobs, values):
        for ch, vs in by_channel.items():
            collected[job.method].setdefault(ch, []).extend(vs)
    for m in ("glr", "pam"):
        for ch in channels:  # the channels' order, whatever the jobs'
            vs = collected[m][ch]
            a = np.array(vs)
            out["J_est"][m][ch] = {"mean": float(a.mean()), "std": float(a.std(ddof=1)) if len(a) > 1 else 0.0}
    return out


def format_table(result: dict) -> str:
    """Ours beside the paper's, one row per method."""
    channels = [c for c in CHANNELS if c in result["J_est"]["glr"]]
    paper = result.get("scenario", "paper-sensor-<S>") == "paper-sensor-<S>"
    head = f"{'method':<6} " + " ".join(f"{c:>20}" for c in channels)
    what = "ours (paper)" if paper else f"on {result['scenario']}"
    lines = [f"J_est over {result['runs']} runs: {what}", head]
    for m in ("glr", "pam"):
        cells = []
        for c in channels:
            r = result["J_est"][m][c]
            cell = f"{r['mean']:.3g}±{r['std']:.2g}"
            if paper:
                cell += f" ({PAPER_TABLE1[m][c][0]:.3g})"
            cells.append(cell.rjust(20))
        lines.append(f"{m.upper():<6} " + " ".join(cells))
    return "\n".join(lines)
