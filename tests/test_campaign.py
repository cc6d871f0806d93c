"""turbojet campaign: the spec, its runs, Dask (local and a real scheduler), restart, evidence.

Every Dask service here is started by the test on 127.0.0.1 without a dashboard and stopped by
it. The runs are short (2-10 s of engine time) so that the whole file stays near a minute.
"""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import time
from pathlib import Path

import cloudpickle
import numpy as np
import pyarrow.parquet as pq
import pytest
from scipy.stats import binomtest

from ecu.config import EcuConfig
from plant_sim.build import PlantOptions
from turbojet.campaign import evidence
from turbojet.campaign.execute import flatten, run_one
from turbojet.campaign.runner import CampaignError, run_campaign
from turbojet.campaign.spec import batches, expand, load_spec
from turbojet.cli import main
from turbojet.commands.campaign import builtin_specs_dir, resolve_spec
from turbojet.metrics import compute_metrics
from turbojet.montecarlo import Job, j_est_one
from turbojet.runs import offline_run
from turbojet_shared.bus import free_port
from turbojet_shared.scenario import ScenarioError

REPO = Path(__file__).resolve().parents[1]
cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the helpers below, to workers


def write_spec(tmp_path: Path, text: str, name: str = "spec.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


SMALL = """
name = "small"
scenarios = ["paper-sensor-T4", "nominal"]
seeds = [1, 3]
duration_s = 2.0
batch_size = 2
[grid]
sensor_fd = ["glr", "pam"]
"""


# -- the spec ----------------------------------------------------------------------------------

@pytest.mark.parametrize(("text", "names"), [
    ('name="x"\nscenarios=["nominal"]\nseeds=[1,2]\ncolour="red"\n', ["colour", "unknown field"]),
    ('name="x"\nscenarios=["nominal"]\nseeds=[3,2]\n', ["seeds", "first <= last"]),
    ('name="x"\nscenarios=["no-such"]\nseeds=[1,2]\n', ["scenarios", "no-such"]),
    ('name="x"\nscenarios=["nominal","nominal"]\nseeds=[1,2]\n', ["repeat"]),
    ('name="x"\nscenarios=["nominal"]\nseeds=[1,2]\n[grid]\nsensor_fd=["kf"]\n',
     ["grid.sensor_fd", "kf"]),
    ('name="x"\nscenarios=["nominal"]\nseeds=[1,2]\n[grid]\nplant_model=["jet"]\n',
     ["plant_model", "jet"]),
    ('name="x"\nscenarios=["nominal"]\nseeds=[1,2]\npaired_clean=["paper-actuator"]\n',
     ["paired_clean", "paper-actuator"]),
    ('name="x"\nscenarios=["nominal"]\nseeds=[1,2]\n[grid]\nplant_b_drift=[0.1]\n',
     ["plant_b_drift", "clm"]),
    ('name = "x"\nscenarios = [\n', ["not valid TOML"]),
])
def test_a_bad_spec_is_named_before_any_run(tmp_path, text, names):
    with pytest.raises(ScenarioError) as exc:
        load_spec(write_spec(tmp_path, text))
    for n in names:
        assert n in str(exc.value)


def test_a_scaled_fault_beyond_its_range_is_an_error_not_a_clip(tmp_path):
    spec, scs, cfg = load_spec(write_spec(tmp_path, 'name="x"\nscenarios=["paper-actuator"]\n'
                                          'seeds=[1,1]\n[grid]\nfault_scale=[3.0]\n'))
    with pytest.raises(ScenarioError, match=r"faults\[0\].*0.5 x fault_scale 3.0 = 1.5"):
        expand(spec, scs, cfg)


def test_the_grid_expands_to_every_combination_and_batches_stay_homogeneous(tmp_path):
    spec, scs, cfg = load_spec(write_spec(tmp_path, SMALL + 'noise_scale = [0.5, 1.0]\n'))
    runs = expand(spec, scs, cfg)
    assert len(runs) == 2 * 2 * 2 * 3  # methods x noise x scenarios x seeds
    assert len({r.key for r in runs}) == len(runs)
    plan = batches(runs, spec.batch_size)
    assert sum(len(b) for _, b in plan) == len(runs)
    for _, b in plan:
        assert len({(r.point, r.scenario.name) for r in b}) == 1
        assert len(b) <= 2
    # the same spec expands to the same keys (a restart finds its batches)
    assert [k for k, _ in plan] == [k for k, _ in batches(expand(spec, scs, cfg), 2)]
    # scaling: the noise of the plant, the fault magnitudes, the duration
    half = [r for r in runs if r.point.noise_scale == 0.5 and r.scenario.name == "paper-sensor-T4"]
    assert half[0].scenario.noise.measurement_std == pytest.approx(0.0002)
    assert half[0].scenario.duration_s == 2.0
    assert half[0].scenario.faults == []  # its onsets (7 s, 23 s) are after the end


def test_a_busy_reference_is_seeded_per_run(tmp_path):
    spec, scs, cfg = load_spec(write_spec(
        tmp_path, 'name="x"\nscenarios=["nominal"]\nseeds=[1,2]\nreference="busy"\n'
        'duration_s=30.0\n'))
    a, b = expand(spec, scs, cfg)
    assert a.scenario.reference != b.scenario.reference
    assert a.scenario.reference == expand(spec, scs, cfg)[0].scenario.reference
    assert all(19000 <= r <= 29000 for _, r in a.scenario.reference.rpm)


def test_every_shipped_spec_loads_and_the_nominal_one_holds_1e6_engine_seconds():
    names = sorted(p.stem for p in builtin_specs_dir().glob("*.toml"))
    assert {"table1", "nominal-envelope", "detectability", "smoke"} <= set(names)
    for n in names:
        spec, _, _ = load_spec(resolve_spec(n))
        assert spec.grid.points()
    spec, scs, _ = load_spec(resolve_spec("nominal-envelope"))
    pts = spec.grid.points()
    assert {p.plant_b_scale for p in pts} == {0.9, 1.0, 1.1}
    assert {p.plant_model for p in pts} == {"clm"} and {p.ecu_model for p in pts} == {"envelope"}
    engine_s = len(pts) * spec.n_seeds * spec.duration_s
    assert engine_s >= 1e6
    assert spec.reference == "busy" and all(not s.faults for s in scs)


# -- one run ------------------------------------------------------------------------------------

def test_a_row_is_the_metrics_json_of_simulate_flattened(tmp_path):
    spec, scs, cfg = load_spec(write_spec(tmp_path, SMALL.replace('duration_s = 2.0',
                                                                  'duration_s = 9.0')))
    run = next(r for r in expand(spec, scs, cfg)
               if r.scenario.name == "paper-sensor-T4" and r.point.sensor_fd == "pam")
    row = run_one(run)
    c = EcuConfig(sensor_fd="pam")
    cols = offline_run(run.scenario, c, seed=run.seed, plant=PlantOptions())
    m = compute_metrics(cols, scenario=run.scenario.name, seed=run.seed,
                        faults=list(run.scenario.faults), method="pam", controller="smc",
                        ftc=True)
    m["faults"][0]["from_level"] = 0.0
    for k, v in flatten(m).items():
        assert row[k] == v, k
    assert row["faults.n"] == 1 and row["engine_time_s"] == 9.0
    assert row["grid.sensor_fd"] == "pam" and row["seed"] == run.seed
    assert math.isfinite(row["j_est.T4"])


def test_a_batch_steps_its_runs_together_with_the_rows_of_each_run_alone(tmp_path):
    from turbojet.campaign.execute import run_batch

    spec, scs, cfg = load_spec(write_spec(tmp_path, """
name = "b"
scenarios = ["paper-sensor-RPM"]
seeds = [1, 3]
duration_s = 9.0
paired_clean = true
[grid]
sensor_fd = ["pam"]
"""))
    runs = expand(spec, scs, cfg)
    together = run_batch(runs)
    for run, row in zip(runs, together):
        alone = run_one(run)
        assert row.keys() == alone.keys()
        for k, v in alone.items():
            if k == "compute_s":
                continue
            if isinstance(v, float):
                assert row[k] == pytest.approx(v, rel=1e-12, abs=1e-15), k
            else:
                assert row[k] == v, k
    assert all("cfi_kg_s" in r and "j_est.RPM" in r for r in together)


# -- Dask: local cluster, restart, failures, a real scheduler -----------------------------------

def test_table1_as_a_campaign_equals_turbojet_montecarlo(tmp_path):
    spec = write_spec(tmp_path, """
name = "t1"
scenarios = ["paper-sensor-RPM", "paper-sensor-T4"]
seeds = [1, 2]
paired_clean = ["paper-sensor-RPM"]
batch_size = 2
[grid]
sensor_fd = ["glr", "pam"]
""")
    summary = run_campaign(spec, tmp_path / "out", workers=2, progress=False, log=lambda s: None)
    (table,) = summary["table1"].values()
    for method in ("glr", "pam"):
        for ch in ("RPM", "T4", "CFI"):
            ref = [j_est_one(Job(method, ch, seed, EcuConfig())) for seed in (1, 2)]
            got = table[method][ch]
            assert got["n"] == 2
            assert got["mean"] == pytest.approx(np.mean(ref), rel=1e-12, abs=0)
            assert got["std"] == pytest.approx(np.std(ref, ddof=1), rel=1e-9, abs=0)
    rows = pq.read_table(tmp_path / "out" / "runs.parquet").to_pylist()
    assert len(rows) == 8
    assert (tmp_path / "out" / "detection.png").is_file()
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["table1"]


def _log():
    lines: list[str] = []
    return lines, lines.append


def test_a_restart_runs_only_what_is_missing(tmp_path):
    spec = write_spec(tmp_path, SMALL)
    out = tmp_path / "out"
    lines, log = _log()
    first = run_campaign(spec, out, workers=2, progress=False, log=log)
    assert "12 runs; 0 done before, 12 to run in 8 batches" in lines[0]
    before = pq.read_table(out / "runs.parquet").to_pylist()
    assert len(before) == 12 and first["campaign"]["runs"] == 12
    victim = min((out / "batches").glob("*.parquet"))
    n_victim = pq.read_table(victim).num_rows
    victim.unlink()
    lines.clear()
    run_campaign(spec, out, workers=1, progress=False, log=log)
    assert f"{12 - n_victim} done before, {n_victim} to run in 1 batches" in lines[0]
    after = pq.read_table(out / "runs.parquet").to_pylist()

    def results(rows):  # the same runs with the same results (the compute time aside)
        return sorted(({k: v for k, v in r.items() if k != "compute_s"} for r in rows),
                      key=lambda r: r["run_key"])

    assert results(after) == results(before)
    # a grown spec (one more seed) runs the new batches only; runs.parquet is the new spec's
    spec.write_text(SMALL.replace("seeds = [1, 3]", "seeds = [1, 4]"))
    lines.clear()
    run_campaign(spec, out, workers=2, progress=False, log=log)
    assert "16 runs; 12 done before, 4 to run in 4 batches" in lines[0]
    assert len(pq.read_table(out / "runs.parquet").to_pylist()) == 16
    inv = json.loads((out / "campaign.json").read_text())["invocations"]
    assert [i["runs"] for i in inv] == [12, n_victim, 4]


def failing_batch(runs):
    """A batch function that fails for the T4 scenario (sent to the workers by value)."""
    from turbojet.campaign.execute import run_batch

    if runs[0].scenario.name == "paper-sensor-T4":
        raise RuntimeError("sensor model exploded")
    return run_batch(runs)


def test_a_failing_batch_is_named_and_the_others_are_kept(tmp_path):
    spec = write_spec(tmp_path, SMALL)
    out = tmp_path / "out"
    lines, log = _log()
    with pytest.raises(CampaignError, match="4 of 8 batches failed.*sensor model exploded"):
        run_campaign(spec, out, workers=2, progress=False, log=log, execute=failing_batch)
    assert sum("failed: RuntimeError: sensor model exploded" in s for s in lines) == 4
    assert len(list((out / "batches").glob("*.parquet"))) == 4
    # what completed is summarised, and says it is not the whole campaign
    assert len(pq.read_table(out / "runs.parquet").to_pylist()) == 6
    part = json.loads((out / "summary.json").read_text())["campaign"]
    assert (part["runs"], part["runs_in_spec"], part["complete"]) == (6, 12, False)
    lines.clear()
    run_campaign(spec, out, workers=2, progress=False, log=log)  # the retry runs the 4 only
    assert "6 done before, 6 to run in 4 batches" in lines[0]
    assert len(pq.read_table(out / "runs.parquet").to_pylist()) == 12


def _set_version(path: Path, version: str) -> None:
    import pyarrow as pa

    t = pq.read_table(path)
    i = t.schema.get_field_index("code_version")
    pq.write_table(t.set_column(i, "code_version", pa.array([version] * t.num_rows)), path)


ONE_SEED = SMALL.replace("seeds = [1, 3]", "seeds = [1, 1]")


def test_rows_of_other_code_are_never_mixed_in_silently(tmp_path):
    spec = write_spec(tmp_path, ONE_SEED)
    out = tmp_path / "out"
    lines, log = _log()
    first = run_campaign(spec, out, workers=1, progress=False, log=log)
    (here,) = first["campaign"]["code_versions"]
    assert first["campaign"]["code_versions"] == {here: 4}
    old = min((out / "batches").glob("*.parquet"))
    n_old = pq.read_table(old).num_rows
    _set_version(old, "0123456789ab")  # as if an earlier version of the code had computed it
    with pytest.raises(CampaignError, match=rf"{n_old} completed runs .* other code \(version "
                       rf"0123456789ab; this code is {here}\).*--stale rerun"):
        run_campaign(spec, out, workers=1, progress=False, log=log)
    kept = run_campaign(spec, out, workers=1, progress=False, log=log, stale="keep")
    assert kept["campaign"]["code_versions"] == {here: 4 - n_old, "0123456789ab": n_old}
    lines.clear()
    again = run_campaign(spec, out, workers=1, progress=False, log=log, stale="rerun")
    assert f"{4 - n_old} done before, {n_old} to run" in lines[0]
    assert again["campaign"]["code_versions"] == {here: 4}
    assert (out / "batches" / "stale-0123456789ab" / old.name).is_file()  # set aside, kept


def other_code_batch(runs):
    """A worker whose code differs from the client's (sent to the workers by value)."""
    from turbojet.campaign.execute import run_batch

    return [{**r, "code_version": "fedcba987654"} for r in run_batch(runs)]


def test_a_worker_with_other_code_fails_its_batch(tmp_path):
    spec = write_spec(tmp_path, ONE_SEED)
    with pytest.raises(CampaignError, match="4 of 4 batches failed.*worker ran other code"):
        run_campaign(spec, tmp_path / "out", workers=1, progress=False, log=lambda s: None,
                     execute=other_code_batch)
    assert not list((tmp_path / "out" / "batches").glob("*.parquet"))


def test_an_interrupted_campaign_keeps_and_summarises_what_is_done(tmp_path, monkeypatch):
    from turbojet.campaign import runner

    spec = write_spec(tmp_path, ONE_SEED)
    out = tmp_path / "out"
    write = runner._write_batch
    calls = []

    def write_then_interrupt(path, rows):  # Ctrl-C after the second completed batch
        write(path, rows)
        calls.append(path)
        if len(calls) == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(runner, "_write_batch", write_then_interrupt)
    with pytest.raises(runner.CampaignInterrupted, match="interrupted: 2 of 4 runs done"):
        run_campaign(spec, out, workers=1, progress=False, log=lambda s: None)
    s = json.loads((out / "summary.json").read_text())["campaign"]
    assert (s["runs"], s["complete"]) == (2, False)
    inv = json.loads((out / "campaign.json").read_text())["invocations"]
    assert inv[-1]["interrupted"] and inv[-1]["runs"] == 2
    # --summary-only: no cluster (an unreachable scheduler is never asked), the same summary
    monkeypatch.setattr(runner, "_write_batch", write)
    only = run_campaign(spec, out, scheduler=f"tcp://127.0.0.1:{free_port()}", progress=False,
                        log=lambda s: None, summary_only=True)
    assert only["campaign"]["runs"] == 2 and not only["campaign"]["complete"]
    done = run_campaign(spec, out, workers=1, progress=False, log=lambda s: None)
    assert done["campaign"]["complete"] and done["campaign"]["runs"] == 4
    with pytest.raises(CampaignError, match="holds no campaign"):
        run_campaign(spec, tmp_path / "empty", progress=False, log=lambda s: None,
                     summary_only=True)


def test_a_campaign_on_a_real_scheduler_and_worker(tmp_path):
    port = free_port()
    addr = f"tcp://127.0.0.1:{port}"
    dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    sched = subprocess.Popen([*dask, "--host", "127.0.0.1", "--port", str(port),
                              "--no-dashboard"], stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
    worker = None
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
                break
            except OSError:
                assert time.monotonic() < deadline, "the scheduler did not come up"
                time.sleep(0.2)
        worker = subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_worker", addr, "--nworkers", "1",
             "--nthreads", "1", "--host", "127.0.0.1", "--no-dashboard"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=REPO)
        spec = write_spec(tmp_path, SMALL.replace("seeds = [1, 3]", "seeds = [1, 1]"))
        summary = run_campaign(spec, tmp_path / "out", scheduler=addr, progress=False,
                               log=lambda s: None)
        assert summary["campaign"]["runs"] == 4
        inv = json.loads((tmp_path / "out" / "campaign.json").read_text())["invocations"]
        assert inv[0]["scheduler"] == addr
    finally:
        for p in (worker, sched):
            if p is not None:
                p.terminate()
                p.wait(timeout=30)


def test_no_scheduler_there_is_a_clear_error(tmp_path):
    spec = write_spec(tmp_path, SMALL)
    with pytest.raises(CampaignError, match="no Dask scheduler at tcp://127.0.0.1:"):
        run_campaign(spec, tmp_path / "out", scheduler=f"tcp://127.0.0.1:{free_port()}",
                     progress=False, log=lambda s: None)


def test_the_cli_names_what_is_wrong(tmp_path, capsys):
    assert main(["campaign", "--spec", "no-such-spec", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "no-such-spec" in err and "table1" in err
    assert main(["campaign", "--spec", "smoke", "--out", str(tmp_path),
                 "--scheduler", "udp://x"]) == 2
    assert "--scheduler must be 'local' or tcp://HOST:PORT" in capsys.readouterr().err
    assert not (tmp_path / "batches").exists()  # nothing started


# -- the evidence, against independent computations ---------------------------------------------

def test_the_false_alarm_bound_is_the_exact_poisson_one():
    # zero events in T hours: -ln(0.05) / T = 2.996 / T ("3/T")
    assert evidence.poisson_upper(0, 100.0) == pytest.approx(-math.log(0.05) / 100.0, rel=1e-12)
    # one event: the root of P(N <= 1; lam) = 0.05, found by bisection here
    lo, hi = 0.0, 20.0
    for _ in range(200):
        mid = (lo + hi) / 2
        if math.exp(-mid) * (1 + mid) > 0.05:
            lo = mid
        else:
            hi = mid
    assert evidence.poisson_upper(1, 10.0) == pytest.approx(lo / 10.0, rel=1e-9)


@pytest.mark.parametrize(("k", "n"), [(0, 20), (7, 20), (20, 20), (1, 3)])
def test_clopper_pearson_matches_scipy_binomtest(k, n):
    ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="exact")
    assert evidence.clopper_pearson(k, n) == pytest.approx((ci.low, ci.high), abs=1e-12)


def _row(method, target, size, detected, delay=0.05, seed=1):
    return {"grid.sensor_fd": method, "faults.n": 1, "faults.0.target": target,
            "faults.0.magnitude": size, "faults.0.from_level": 0.0,
            "faults.0.detected": detected, "faults.0.isolated_as": target if detected else None,
            "faults.0.detection_delay_s": delay if detected else None}


def test_minimum_detectable_is_where_detection_holds_from_on():
    rows = ([_row("glr", "P2", 0.002, s < 5) for s in range(20)]  # 25 %
            + [_row("glr", "P2", 0.005, s < 19) for s in range(20)]  # 95 %
            + [_row("glr", "P2", 0.01, True) for _ in range(20)]
            + [_row("pam", "P2", 0.005, True) for _ in range(20)]
            + [_row("pam", "P2", 0.01, s < 10) for s in range(20)])  # not monotone: 0.01 fails
    det = evidence._detection(rows)
    assert det["min_detectable"]["glr"]["P2"] == 0.005
    assert det["min_detectable"]["pam"]["P2"] is None
    p = {pt["size"]: pt["p"] for pt in det["probability"]["glr"]["P2"]}
    assert p == {0.002: 0.25, 0.005: 0.95, 0.01: 1.0}
    assert det["delay_s"]["glr"]["P2"]["n"] == 5 + 19 + 20
    # a change of level (from 2 % to 1 %) is not a fresh onset: not counted
    change = _row("glr", "T4", 0.01, False)
    change["faults.0.from_level"] = 0.02
    assert "T4" not in evidence._detection([change])["probability"].get("glr", {})
