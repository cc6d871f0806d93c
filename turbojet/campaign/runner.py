"""Running a campaign: its batches out to Dask distributed, their rows into DIR, restartable.

``DIR`` holds::

    spec.toml          the spec as given (the campaign's record of what was asked)
    campaign.json      manifest: the spec's run count, each invocation's runs and wall time
    batches/<key>.parquet   the rows of one completed batch (written atomically)
    batches/stale-<code>/   batches of another code version, set aside (``stale="rerun"``)
    runs.parquet       every run of the spec, one row each (assembled from the batches)
    summary.json       the evidence (:mod:`turbojet.campaign.evidence`)
    detection.png, delays.png   detection probability against size; delay CDFs

A run's key hashes all of it (grid point, scaled scenario, seed, ECU config); the batch files
record the keys of their rows, so a restarted campaign runs only the runs no batch file holds,
a grown spec runs only its new runs, and runs.parquet holds the current spec's runs only (in
the spec's order). A batch that raises is reported by its
key and the error, the others go on, and nothing completed is lost.

Every row records the code version that computed it
(:func:`~turbojet.campaign.execute.code_version`). A restart after a change of the code finds
rows of another version: ``stale="error"`` (default) stops before running anything and says
so; ``"rerun"`` sets their batch files aside (``batches/stale-<code>/``) and computes those
runs again; ``"keep"`` uses them as they are (summary.json counts the rows per version). A
worker whose code differs from the client's fails its batch instead of mixing results.

An interrupted campaign (Ctrl-C) or one with failed batches still writes runs.parquet and
summary.json of the runs done so far, marked ``complete: false``; ``summary_only`` writes them
from the batch files without running anything.

The cluster: ``local`` starts a Dask LocalCluster of ``workers`` single-threaded worker
processes on 127.0.0.1 (no dashboard); ``tcp://HOST:PORT`` uses a running scheduler, whose
workers must have this project installed (docs/campaigns.md).
"""

from __future__ import annotations

import json
import logging
import os
import re
import time
from collections import Counter
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

from turbojet.campaign.spec import CampaignSpec, RunSpec, batches, expand, load_spec
from turbojet_shared.scenario import ScenarioError

__all__ = ["CampaignError", "run_campaign"]

_TCP = re.compile(r"^tcp://[^\s:/]+:\d{1,5}$")
EXTRA_HINT = "turbojet campaign needs the campaign extra: pip install -e '.[campaign]'"


class CampaignError(RuntimeError):
    """A campaign could not run (scheduler unreachable, batches that raised); the message
    says which and what was kept."""


class CampaignInterrupted(CampaignError):
    """The campaign was interrupted; what completed is kept (and summarised)."""


STALE_CHOICES = ("error", "rerun", "keep")


def _imports():
    try:
        import pyarrow  # noqa: F401
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError as exc:
        raise ScenarioError(f"{EXTRA_HINT} ({exc})") from None
    return Client, LocalCluster, as_completed


def check_scheduler(scheduler: str) -> str:
    if scheduler == "local" or _TCP.match(scheduler):
        return scheduler
    raise ScenarioError(f"--scheduler must be 'local' or tcp://HOST:PORT, got {scheduler!r}")


@contextmanager
def dask_client(scheduler: str, workers: int):
    """A Dask client on a LocalCluster (127.0.0.1, no dashboard) or on ``scheduler``."""
    Client, LocalCluster, _ = _imports()
    if scheduler == "local":
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               host="127.0.0.1", scheduler_port=0, dashboard_address=None,
                               silence_logs=logging.ERROR)
        try:
            with Client(cluster) as client:
                yield client
        finally:
            cluster.close()
        return
    try:
        client = Client(scheduler, timeout="5s")
    except OSError as exc:
        raise CampaignError(f"no Dask scheduler at {scheduler}: {exc}") from None
    try:
        yield client
    finally:
        client.close()


def _write_batch(path: Path, rows: list[dict]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    tmp = path.with_suffix(".tmp")
    pq.write_table(pa.Table.from_pylist(_uniform(rows)), tmp)
    os.replace(tmp, path)


def _uniform(rows: list[dict]) -> list[dict]:
    """Every row with every key (missing: None); ints of a float column as floats."""
    keys = list(dict.fromkeys(k for r in rows for k in r))
    floats = {k for r in rows for k, v in r.items() if isinstance(v, float)}
    out = []
    for r in rows:
        row = {}
        for k in keys:
            v = r.get(k)
            if k in floats and isinstance(v, int) and not isinstance(v, bool):
                v = float(v)
            row[k] = v
        out.append(row)
    return out


def _done(out: Path) -> dict[str, tuple[str | None, Path]]:
    """Run key -> (code version, batch file) of every completed batch in ``out`` (version None:
    a file written before rows recorded it)."""
    import pyarrow.parquet as pq

    done: dict[str, tuple[str | None, Path]] = {}
    for f in sorted((out / "batches").glob("*.parquet")):
        names = pq.read_schema(f).names
        cols = ["run_key"] + (["code_version"] if "code_version" in names else [])
        t = pq.read_table(f, columns=cols).to_pydict()
        versions = t.get("code_version") or [None] * len(t["run_key"])
        for k, v in zip(t["run_key"], versions):
            done.setdefault(k, (v, f))
    return done


def _stale(done: dict, keys: set[str], here: str, out: Path, policy: str) -> set[str]:
    """The spec's runs done by other code: an error, set aside to run again, or kept (the
    module docstring); returns the keys that count as done."""
    stale = {k for k in keys & done.keys() if done[k][0] != here}
    ok = (keys & done.keys()) - stale
    if not stale or policy == "keep":
        return ok | stale
    if policy == "error":
        versions = sorted({str(done[k][0]) for k in stale})
        raise CampaignError(
            f"{len(stale)} completed runs in {out} were computed by other code (version "
            f"{', '.join(versions)}; this code is {here}). Use a new --out, or --stale rerun to "
            "compute them again with this code (their batch files are set aside, not deleted), "
            "or --stale keep to use them as they are")
    files = {done[k][1]: done[k][0] for k in stale}  # a batch file's rows share one version
    for f, version in sorted(files.items()):
        dest = out / "batches" / f"stale-{version}"
        dest.mkdir(exist_ok=True)
        os.replace(f, dest / f.name)
    return ok


def _assemble(out: Path, keys: list[str]):
    """runs.parquet: the rows of the spec's runs (``keys``, in that order) from the batches."""
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    tables = [pq.read_table(f) for f in sorted((out / "batches").glob("*.parquet"))]
    table = pa.concat_tables(tables, promote_options="permissive")
    want = pa.array(keys)
    table = table.filter(pc.is_in(table.column("run_key"), value_set=want))
    first = {}  # one row per run (a run in two batch files: the first)
    for i, k in enumerate(table.column("run_key").to_pylist()):
        first.setdefault(k, i)
    table = table.take(pa.array([first[k] for k in keys if k in first], type=pa.int64()))
    tmp = out / "runs.parquet.tmp"
    pq.write_table(table, tmp)
    os.replace(tmp, out / "runs.parquet")
    return table


def _manifest(out: Path, spec: CampaignSpec, n_runs: int) -> dict:
    path = out / "campaign.json"
    old = json.loads(path.read_text()) if path.is_file() else {}
    return {"name": spec.name, "runs": n_runs, "invocations": old.get("invocations", [])}


def run_campaign(spec_path: str | Path, out: Path, *, scheduler: str = "local", workers: int = 2,
                 progress: bool = True, log: Callable[[str], None] = print,
                 execute: Callable[[list[RunSpec]], list[dict]] | None = None,
                 stale: str = "error", summary_only: bool = False) -> dict:
    """Run (or finish) the campaign of ``spec_path`` into ``out``; returns the summary.

    ``execute`` is the batch function sent to the workers (default
    :func:`turbojet.campaign.execute.run_batch`). ``stale``: what to do with rows of another
    code version (module docstring). ``summary_only``: run nothing, summarise what is done.
    Raises :class:`CampaignInterrupted` on Ctrl-C and :class:`CampaignError` when batches
    failed, after writing the summary of what completed."""
    from tqdm import tqdm

    from turbojet.campaign.execute import code_version, run_batch

    check_scheduler(scheduler)
    if workers < 1:
        raise ScenarioError(f"--workers must be at least 1, got {workers}")
    if stale not in STALE_CHOICES:
        raise ScenarioError(f"--stale must be one of {', '.join(STALE_CHOICES)}, got {stale!r}")
    _, _, as_completed = _imports()
    spec_path = Path(spec_path)
    spec, scenarios, config = load_spec(spec_path)
    runs = expand(spec, scenarios, config)
    keys = [r.key for r in runs]
    if summary_only and not (out / "batches").is_dir():
        raise CampaignError(f"{out} holds no campaign (no batches/ folder) to summarise")
    (out / "batches").mkdir(parents=True, exist_ok=True)
    if not summary_only:
        (out / "spec.toml").write_text(spec_path.read_text(encoding="utf-8"), encoding="utf-8")
    here = code_version()
    done = _stale(_done(out), set(keys), here, out, "keep" if summary_only else stale)
    manifest = _manifest(out, spec, len(runs))
    if summary_only:
        log(f"campaign {spec.name}: {len(done)} of {len(runs)} runs done; summary only")
        return _finish(out, spec, keys, 0.0, manifest["invocations"])
    todo = batches([r for r in runs if r.key not in done], spec.batch_size)
    n_todo = sum(len(b) for _, b in todo)
    log(f"campaign {spec.name}: {len(runs)} runs; {len(runs) - n_todo} done before, "
        f"{n_todo} to run in {len(todo)} batches (code {here})")
    t0 = time.perf_counter()
    failed: dict[str, str] = {}
    interrupted = False
    if todo:
        fn = execute or run_batch
        with dask_client(scheduler, workers) as client, \
                tqdm(total=n_todo, unit="run", disable=not progress, desc=spec.name) as bar:
            futures = {client.submit(fn, b, key=f"campaign-{k}", pure=False): (k, b)
                       for k, b in todo}
            try:
                for fut in as_completed(futures):
                    k, b = futures[fut]
                    try:
                        rows = fut.result()
                        theirs = {r.get("code_version") for r in rows}
                        if theirs != {here}:
                            raise CampaignError(f"the worker ran other code (version "
                                                f"{', '.join(map(str, theirs))}; the client's "
                                                f"is {here}): install the same on every worker")
                    except Exception as exc:  # noqa: BLE001 -- whatever a batch raised, the others go on
                        failed[k] = f"{type(exc).__name__}: {exc}"
                        log(f"batch {k} ({b[0].scenario.name}, {b[0].point.label}, seeds "
                            f"{b[0].seed}..{b[-1].seed}) failed: {failed[k]}")
                    else:
                        _write_batch(out / "batches" / f"{k}.parquet", rows)
                    bar.update(len(b))
            except KeyboardInterrupt:
                interrupted = True
                client.cancel(list(futures))
    wall = time.perf_counter() - t0
    n_run = len(set(keys) & _done(out).keys()) - len(done)  # the runs this invocation kept
    manifest["invocations"].append({"runs": n_run, "wall_s": round(wall, 3),
                                    "scheduler": scheduler, "workers": workers,
                                    "code_version": here, "interrupted": interrupted,
                                    "failed_batches": sorted(failed)})
    (out / "campaign.json").write_text(json.dumps(manifest, indent=2) + "\n")
    summary = _finish(out, spec, keys, wall, manifest["invocations"])
    c = summary["campaign"]
    if interrupted:
        raise CampaignInterrupted(
            f"interrupted: {c['runs']} of {len(runs)} runs done, kept in {out / 'batches'}; "
            "summary.json covers them (complete: false). Run the same command again to finish")
    if failed:
        raise CampaignError(
            f"{len(failed)} of {len(todo)} batches failed (first: {next(iter(failed.values()))});"
            f" the {len(todo) - len(failed)} others are kept in {out / 'batches'} and summarised "
            "(complete: false); run the same command again to retry only the failed ones")
    return summary


def _finish(out: Path, spec: CampaignSpec, keys: list[str], wall: float,
            invocations: list[dict]) -> dict:
    """runs.parquet, summary.json and the figures of the spec's runs done so far."""
    from turbojet.campaign.evidence import summarize, write_figures

    rows = _assemble(out, keys).to_pylist() if list((out / "batches").glob("*.parquet")) else []
    if not rows:  # no run of this spec done: no table (an old one would be another spec's)
        (out / "runs.parquet").unlink(missing_ok=True)
    summary = summarize(rows, spec, wall_s=wall, invocations=invocations)
    versions = Counter(str(r.get("code_version")) for r in rows)
    summary["campaign"].update(complete=len(rows) == len(keys), runs_in_spec=len(keys),
                               code_versions=dict(versions))
    write_figures(summary, out)
    summary["detection"].pop("delays_raw")  # every delay is in runs.parquet already
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
