"""Monte Carlo pieces: one J_est against an independent computation, table and JSON shape."""

import numpy as np

from ecu.config import EcuConfig
from turbojet.montecarlo import CHANNELS, PAPER_TABLE1, Job, format_table, j_est_one
from turbojet.runs import offline_run
from turbojet_shared.scenario import load_scenario


def test_j_est_is_the_rmse_in_sensor_units():
    cfg = EcuConfig()
    j = j_est_one(Job("glr", "P4", 3, cfg))
    cols = offline_run(load_scenario("paper-sensor-P4"), cfg, seed=3)
    t = cols["t"]
    e = (cols["bias_true_P4"] - cols["bias_hat_glr_P4"])[t >= 7.0] * 1643.0
    assert j == np.sqrt((e**2).mean())
    assert 0 < j < 0.02 * 1643.0  # well below the bias itself


def test_table_lists_ours_beside_the_paper():
    fake = {"runs": 3, "J_est": {m: {c: {"mean": 1.0, "std": 0.1} for c in CHANNELS}
                                 for m in ("glr", "pam")}}
    text = format_table(fake)
    assert "GLR" in text and "PAM" in text and f"({PAPER_TABLE1['glr']['RPM'][0]:.3g})" in text


def test_custom_scenario_gives_its_biased_channels():
    import sys

    import pytest

    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
    from fdutil import make_scenario

    from turbojet.montecarlo import channels_of, monte_carlo

    sc = make_scenario([("T4", 1.0, -0.02)], duration=2.5, seed=1)
    assert channels_of(sc) == ("T4", "CFI")
    with pytest.raises(ValueError, match="biases no sensor"):
        channels_of(make_scenario([("actuator", 1.0, 0.3)], duration=2.0))
    res = monte_carlo(2, EcuConfig(), workers=1, progress=False, scenario=sc)
    assert set(res["J_est"]["glr"]) == {"T4", "CFI"} and res["runs"] == 2
    assert res["scenario"] == "custom"
    for m in ("glr", "pam"):
        assert 0 < res["J_est"][m]["T4"]["mean"] < 0.02 * 743.0
    assert "on custom" in format_table(res)
