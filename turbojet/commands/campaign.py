"""``turbojet campaign``: a grid of scenarios x seeds x settings on Dask, with its evidence.

The spec is a TOML file or the name of a shipped one (``table1``, ``detectability``,
``nominal-envelope``, ``smoke``; the folder campaigns/). Results go to --out: runs.parquet (a
row per run), summary.json (false-alarm rate and its 95 % bound, detection probability against
fault size, delays, J_est), figures. Run the same command again to finish an interrupted
campaign: completed batches are kept and not run again; --summary-only summarises what is
done; rows of other code are not mixed in (--stale; docs/campaigns.md).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

__all__ = ["add_parser", "resolve_spec", "run"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("campaign", help="fault campaigns at scale on Dask: runs.parquet, "
                       "summary.json (false-alarm bound, detection probability), figures",
                       description=__doc__.split("\n\n")[0].replace("``", ""))
    p.add_argument("--spec", required=True,
                   help="campaign spec TOML, or a shipped spec's name (--list-specs)")
    p.add_argument("--out", type=Path, required=True, help="output folder (kept across "
                   "restarts: completed batches are not run again)")
    p.add_argument("--scheduler", default="local", metavar="local|tcp://HOST:PORT",
                   help="'local': a Dask LocalCluster on 127.0.0.1; else a running scheduler")
    p.add_argument("--workers", type=int, default=2,
                   help="worker processes of the local cluster")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--stale", choices=("error", "rerun", "keep"), default="error",
                   help="rows in --out computed by other code: stop (default), compute them "
                   "again (their batch files are set aside), or keep them")
    p.add_argument("--summary-only", action="store_true",
                   help="run nothing: runs.parquet and summary.json of the runs done so far")
    p.set_defaults(func=run)


def builtin_specs_dir() -> Path:
    from importlib import resources

    packaged = Path(str(resources.files("turbojet_shared") / "data" / "campaigns"))
    if packaged.is_dir():
        return packaged
    return Path(__file__).resolve().parents[2] / "campaigns"


def resolve_spec(spec: str) -> Path:
    """A path as given, or the shipped spec of that name."""
    from turbojet_shared.scenario import ScenarioError

    path = Path(spec)
    if path.is_file():
        return path
    shipped = builtin_specs_dir() / f"{spec}.toml"
    if shipped.is_file():
        return shipped
    names = sorted(p.stem for p in builtin_specs_dir().glob("*.toml"))
    raise ScenarioError(f"campaign spec {spec!r}: not a file, and not one of the shipped "
                        f"specs ({', '.join(names)})")


def run(args: argparse.Namespace) -> int:
    from turbojet.campaign.runner import CampaignError, CampaignInterrupted, run_campaign
    from turbojet.montecarlo import format_table

    try:
        summary = run_campaign(resolve_spec(args.spec), args.out, scheduler=args.scheduler,
                               workers=args.workers, progress=not args.no_progress,
                               stale=args.stale, summary_only=args.summary_only)
    except CampaignInterrupted as exc:
        print(f"turbojet campaign: {exc}")
        return 130
    except CampaignError as exc:
        print(f"turbojet campaign: {exc}")
        return 1
    c, fa = summary["campaign"], summary["false_alarms"]
    part = "" if c["complete"] else f" of {c['runs_in_spec']} (not complete)"
    print(f"{c['runs']} runs{part}, {c['engine_hours']:.3f} engine-hours, wall "
          f"{c['wall_s_this_invocation']:.1f} s this time ({c['wall_s_total']:.1f} s in all)")
    for what in ("all_runs", "nominal_runs"):
        r = fa[what]
        if r["runs"]:
            print(f"false alarms, {what.replace('_', ' ')}: {r['events']} in "
                  f"{r['engine_hours']:.3f} h; 95 % upper bound {r['upper95_per_hour']:.3g}/h")
    md = summary["detection"]["min_detectable"]
    for method, by_t in md.items():
        cells = ", ".join(f"{t} {'-' if v is None else f'{v:g}'}" for t, v in by_t.items())
        print(f"minimum detectable ({method}, p >= 0.95): {cells}")
    for rest, by_method in summary["table1"].items():
        # the paper's Table 1 where a grid point plays the paper's scenarios as they are
        as_paper = "fault_scale=1.0," in rest and rest.endswith("noise_scale=1.0")
        if set(by_method) == {"glr", "pam"} and as_paper:
            result = {"runs": c["seeds"][1] - c["seeds"][0] + 1, "scenario": "paper-sensor-<S>",
                      "J_est": by_method}
            if len(summary["table1"]) > 1:
                print(rest)
            print(format_table(result))
    runs = args.out / "runs.parquet"
    print(json.dumps({"out": str(args.out), "summary": str(args.out / "summary.json"),
                      "runs": str(runs) if c["runs"] else None}))
    return 0
