"""The `turbojet` command line: outputs of simulate and clear errors for bad input."""

import csv
import json
import textwrap

import pytest

from turbojet.cli import main
from turbojet_shared.model import SENSORS

SHORT = """
name = "short"
duration_s = 4.0
seed = 3
[reference]
rpm = [[0.0, 27000.0], [1.0, 27800.0]]
[[faults]]
target = "T4"
kind = "bias"
onset_s = 2.0
magnitude = -0.02
"""


@pytest.fixture(scope="module")
def sim_out(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim")
    sc = d / "short.toml"
    sc.write_text(textwrap.dedent(SHORT))
    assert main(["simulate", "--scenario", str(sc), "--out", str(d / "out"), "--compare"]) == 0
    return d / "out"


def test_simulate_writes_metrics_trace_and_figures(sim_out):
    m = json.loads((sim_out / "metrics.json").read_text())
    assert m["scenario"] == "short" and m["seed"] == 3 and m["ticks"] == 400
    assert {"rpm_rmse", "rpm_max_abs_error", "actuator_faults"} <= set(m["tracking"])
    (f,) = m["faults"]
    assert f["target"] == "T4" and f["kind"] == "bias" and f["onset_s"] == 2.0
    assert f["detected"] and f["isolated_as"] == "T4" and f["detection_delay_s"] <= 0.2
    assert m["false_alarms"] == 0 and m["controller"] == "smc"
    with (sim_out / "trace.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 400
    need = {"t", "rpm_ref", "rpm_true", "rpm_meas", "fuel_cmd", "beta_true", "beta_hat",
            "d_beta", "s", "u_l", "u_n", "mode", "stat_innovation"}
    need |= {f"bias_true_{s}" for s in SENSORS} | {f"bias_hat_glr_{s}" for s in SENSORS}
    need |= {f"bias_hat_pam_{s}" for s in SENSORS} | {f"stat_glr_{s}" for s in SENSORS}
    need |= {"p2_true", "t2_true", "p3_true", "t3_true", "p4_true", "t4_true", "t4_rec"}
    assert need <= set(rows[0])
    assert float(rows[250]["bias_true_T4"]) == -0.02 and float(rows[150]["bias_true_T4"]) == 0.0
    for png in ("response.png", "fd_T4.png", "ftc_compare.png"):
        assert (sim_out / png).stat().st_size > 10_000


def test_simulate_seed_override_changes_the_run(sim_out, tmp_path):
    sc = tmp_path / "short.toml"
    sc.write_text(textwrap.dedent(SHORT))
    assert main(["simulate", "--scenario", str(sc), "--out", str(tmp_path / "o"), "--seed", "9"]) == 0
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["seed"] == 9
    assert m["tracking"] != json.loads((sim_out / "metrics.json").read_text())["tracking"]


@pytest.mark.parametrize(
    "argv,words",
    [
        (["simulate", "--scenario", "nominal", "--seed", "-1"], "seed must be >= 0"),
        (["simulate", "--scenario", "nominal", "--controller", "lqr"], "invalid choice"),
        (["simulate", "--scenario", "no-such"], "unknown scenario"),
    ],
)
def test_bad_arguments_are_named(argv, words, capsys, tmp_path):
    try:
        rc = main([*argv, "--out", str(tmp_path / "o")])
    except SystemExit as e:  # argparse
        rc = e.code
    assert rc == 2
    assert words in capsys.readouterr().err


def test_report_on_a_garbage_log_is_a_clear_error(tmp_path, capsys):
    log = tmp_path / "bad.log"
    log.write_text("garbage line\n")
    assert main(["report", str(log), "--out", str(tmp_path / "o")]) == 2
    assert "not a readable candump" in capsys.readouterr().err
    assert main(["report", str(tmp_path / "missing.log")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_plant_can_differ_from_the_ecu_model(tmp_path, capsys):
    """--plant-b-scale: a plant whose fuel gain is 20 % lower than the ECU's design model still
    tracks (integral action) but needs more fuel; a bad model file is named."""
    outs = {}
    for scale in ("1.0", "0.8"):
        d = tmp_path / scale
        assert main(["simulate", "--scenario", "nominal", "--out", str(d),
                     "--plant-b-scale", scale]) == 0
        with (d / "trace.csv").open() as fh:
            rows = list(csv.DictReader(fh))
        outs[scale] = (float(rows[-1]["fuel_cmd"]), json.loads((d / "metrics.json").read_text()))
    # the same rpm above the operating point needs 1/0.8 of the fuel deviation (u0 = 100 g/s)
    ratio = (outs["0.8"][0] - 100.0) / (outs["1.0"][0] - 100.0)
    assert ratio == pytest.approx(1 / 0.8, rel=0.1)
    for _, m in outs.values():
        assert m["tracking"]["rpm_rmse"] < 100.0
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n')
    capsys.readouterr()
    assert main(["simulate", "--scenario", "nominal", "--out", str(tmp_path / "b"),
                 "--plant-model", str(bad)]) == 2
    assert "invalid engine model" in capsys.readouterr().err


# --- the operator's command lines: versions, defaults in help, built-in scenarios ------------


def _walk(parser, name):
    import argparse

    yield name, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub_name, sub in action.choices.items():
                yield from _walk(sub, f"{name} {sub_name}")


def _entry_parsers():
    import ecu.__main__ as ecu_main
    import plant_sim.__main__ as plant_main
    from turbojet.cli import build_parser

    return [*_walk(build_parser(), "turbojet"), ("python -m ecu", ecu_main.build_parser()),
            ("python -m plant_sim", plant_main.build_parser())]


def test_every_option_has_help_and_shows_its_default():
    for name, parser in _entry_parsers():
        text = parser.format_help()
        for action in parser._actions:
            if not action.option_strings or action.help == "==SUPPRESS==":
                continue
            assert action.help, f"{name}: {action.option_strings} has no help"
            if action.default not in (None, False, "==SUPPRESS==") \
                    and action.option_strings[0] not in ("--help", "--version"):
                assert "default" in parser._get_formatter()._format_action(action), \
                    f"{name}: {action.option_strings} hides its default"
        assert "usage:" in text


@pytest.mark.parametrize("argv", [["-m", "turbojet", "--version"], ["-m", "ecu", "--version"],
                                  ["-m", "plant_sim", "--version"]])
def test_version_on_every_entry_point(argv):
    import subprocess
    import sys

    from turbojet_shared.cliargs import project_version

    proc = subprocess.run([sys.executable, *argv], capture_output=True, text=True, timeout=120,
                          check=False)
    assert proc.returncode == 0, proc.stderr
    assert project_version() in proc.stdout and "turbojet-ftc" in proc.stdout


def test_ecu_help_names_its_environment():
    import ecu.__main__ as ecu_main

    text = ecu_main.build_parser().format_help()
    assert "TURBOJET_ECU_MODE" in text and "TURBOJET_ECU_CORE__FTC" in text
    assert "TURBOJET_BUS" in text


def test_scenarios_lists_the_built_ins_and_names_are_case_insensitive(capsys):
    from turbojet_shared.scenario import builtin_scenarios, load_scenario

    assert main(["scenarios"]) == 0
    out = capsys.readouterr().out
    for name in builtin_scenarios():
        assert name in out
    assert "actuator loss 0.5 at 7 s" in out
    assert load_scenario("paper-sensor-rpm").name == "paper-sensor-RPM"
    assert load_scenario("PAPER-ACTUATOR").name == "paper-actuator"
    assert main(["scenarios", "--json"]) == 0
    rows = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert {r["name"] for r in rows} == set(builtin_scenarios())


def test_the_command_line_starts_without_scipy_or_matplotlib(tmp_path):
    """`turbojet --help` and `turbojet drill` need neither (they cost 1.4 s idle and 23 s on a
    loaded host); a command that computes imports them itself."""
    import os
    import subprocess
    import sys

    code = ("import sys\n"
            "from turbojet.cli import build_parser, main\n"
            "build_parser().format_help()\n"
            "assert main(['drill', '--bus', 'virtual', '--timeout', '0.05', 'arm']) == 3\n"
            "print(sorted(m for m in ('scipy', 'matplotlib') if m in sys.modules))\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120, check=False,
                          env={**os.environ, "XDG_CONFIG_HOME": str(tmp_path)})
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == "[]", proc.stdout


def test_pi_rec_is_a_controller_choice_everywhere():
    from turbojet.cli import build_parser

    p = build_parser()
    for cmd in (["simulate", "--scenario", "nominal"], ["run", "--scenario", "nominal"],
                ["montecarlo"]):
        assert p.parse_args([*cmd, "--controller", "pi-rec"]).controller == "pi-rec"


def test_trace_columns_are_documented_and_the_same_from_simulate_and_run(sim_out):
    """docs/trace.md is the table of turbojet/trace.py (column, unit, source); simulate writes
    exactly those columns (run and report write them too: tests/test_rig.py)."""
    from pathlib import Path

    from turbojet.trace import CSV_COLUMNS, doc_table

    doc = (Path(__file__).resolve().parents[1] / "docs" / "trace.md").read_text()
    assert doc_table() in doc
    header = (sim_out / "trace.csv").read_text().splitlines()[0].split(",")
    assert tuple(header) == CSV_COLUMNS


def test_figure_helpers_label_onsets_mark_detections_and_shade_stale_input():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from turbojet.plots import _degraded, _detections, _onsets
    from turbojet_shared.scenario import Fault

    t = np.arange(0, 10, 0.01)
    mode = np.zeros(t.size)
    mode[300:350] = 4  # degraded: stale input
    mode[600:610] = 4
    fig, ax = plt.subplots()
    faults = [Fault(target="P2", kind="bias", onset_s=2.0, magnitude=0.02)]
    _onsets(ax, faults, label=True)
    _detections(ax, {"faults": [{"target": "P2", "onset_s": 2.0, "detected": True,
                                 "detection_delay_s": 0.05}]}, label=True)
    _degraded(ax, {"t": t, "mode": mode}, label=True)
    texts = [x.get_text() for x in ax.texts]
    assert "P2 +2.0% @ 2 s" in texts and "detected +0.05 s" in texts
    assert [ln.get_marker() for ln in ax.lines].count("v") == 1
    assert len(ax.patches) == 2  # two shaded spans
    labels = ax.get_legend_handles_labels()[1]
    assert "detected" in labels and "stale input / held command" in labels
    plt.close(fig)


def test_plant_start_tick_beyond_the_run_or_unreachable_is_a_clear_error(capsys):
    """plant_sim --start-tick at or beyond the run's end: one line and exit 2 (before any bus
    is opened); a negative one is argparse's error."""
    from plant_sim.__main__ import main as plant_main

    assert plant_main(["--scenario", "nominal", "--bus", "virtual", "--start-tick",
                       "999999"]) == 2
    err = capsys.readouterr().err
    assert "--start-tick 999999" in err and "beyond the run's end" in err
    with pytest.raises(SystemExit) as exc:  # argparse's own exit 2
        plant_main(["--scenario", "nominal", "--bus", "virtual", "--start-tick", "-3"])
    assert exc.value.code == 2 and "--start-tick" in capsys.readouterr().err
