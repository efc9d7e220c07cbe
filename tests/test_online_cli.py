"""``uqreplay LOG --calibrator online``: the summary's online cells (schema, the figures recomputed from the
calibrator, the offline cell kept whole), the warm start from ``--calibration FILE``, and the options' errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from jsonschema import Draft202012Validator

from replay.cli import main
from replay.io.native.writer import write_native_log
from replay.io.schemas import schema_json
from replay.sim import SimConfig, simulate

ALPHAS = ("0.2", "0.1", "0.05")
LABELS = ("normal_driving", "lane_change", "intersection", "roundabout", "all")


@pytest.fixture(scope="module")
def drives(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A 150 s drive whose predictor's errors double at 75 s, and an unshifted drive to calibrate on."""
    d = tmp_path_factory.mktemp("online_cli")
    shifted, calib = d / "shifted.mcap", d / "calib.mcap"
    write_native_log(shifted, simulate(SimConfig(seed=3, duration_s=150.0, shift="predictor", shift_at_s=75.0)))
    write_native_log(calib, simulate(SimConfig(seed=4, duration_s=150.0)))
    return {"dir": d, "shifted": shifted, "calib": calib}


def _run(args: list[str]) -> int:
    return main([*args, "--no-mcap", "--no-rrd", "--workers", "1"])


@pytest.fixture(scope="module")
def online_summary(drives: dict[str, Path]) -> dict:
    out = drives["dir"] / "pid"
    assert _run([str(drives["shifted"]), "--out-dir", str(out), "--calibrator", "online", "--online-method", "pid",
                 "--online-warmup-s", "30", "--online-refresh-s", "30"]) == 0
    return json.loads((out / "shifted.summary.json").read_text())


def test_online_summary_validates_and_says_what_each_cell_is(online_summary: dict) -> None:
    Draft202012Validator(schema_json("uqreplay.Summary")).validate(online_summary)
    assert online_summary["config"]["online"]["method"] == "pid"
    for key, block in online_summary["predictors"].items():
        assert block["calibrator"] == "online-pid"
        for label in LABELS:
            for a in ALPHAS:
                cell = block["scenarios"][label]["alphas"][a]
                assert cell["calibrator"] == "online-pid" and cell["offline"]["calibrator"] == "offline-copula"
                assert cell["window_s"] == 30.0 and cell["target_coverage"] == round(1 - float(a), 6)
                assert cell["n_online"] + cell["n_unscored"] == block["scenarios"][label]["counts"]["complete"]
                same = cell["offline"]["same_instances"]
                assert same["n_instances"] <= cell["n_online"]
                if cell["n_online"]:
                    assert cell["guarantee"] == "long_run" and cell["long_run_bound"] > 0
                    assert f"<= {cell['long_run_bound']:.3g}" in cell["guarantee_text"]
                # the offline cell is the whole offline cell: its held-out coverage, guarantee, critical times
                for k in ("coverage_ci_95", "n_units_cal", "critical_time_s", "guarantee_text"):
                    assert k in cell["offline"]


def test_online_figures_on_a_shift(online_summary: dict) -> None:
    """The predictor's errors double at 75 s: the online calibrator's long-run coverage stays near target in the
    pooled class, where it has the most predictions."""
    for block in online_summary["predictors"].values():
        cell = block["scenarios"]["all"]["alphas"]["0.1"]
        assert cell["n_online"] > 400
        assert abs(cell["coverage"] - 0.9) <= max(0.05, cell["long_run_bound"])
        assert cell["worst_window_coverage"] <= cell["coverage"]


def test_warm_start_from_a_saved_calibration_scores_every_prediction(drives: dict[str, Path]) -> None:
    cal = drives["dir"] / "cal.json"
    assert main(["calibrate", str(drives["calib"]), "-o", str(cal), "--workers", "1"]) == 0
    out = drives["dir"] / "warm"
    assert _run([str(drives["shifted"]), "--out-dir", str(out), "--calibrator", "online", "--calibration", str(cal)]) == 0
    doc = json.loads((out / "shifted.summary.json").read_text())
    Draft202012Validator(schema_json("uqreplay.Summary")).validate(doc)
    for block in doc["predictors"].values():
        for label in LABELS:
            for a in ALPHAS:
                cell = block["scenarios"][label]["alphas"][a]
                assert cell["calibrator"] == "online-pid"
                if cell["offline"]["status"] == "ok" or label == "all":
                    assert cell["n_unscored"] == 0
                # a saved calibration is applied to every instance: the same predictions on both sides
                assert cell["offline"]["same_instances"]["n_instances"] == cell["n_online"]


def test_offline_cells_name_their_calibrator(tiny_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "offline"
    assert _run([str(tiny_log), "--out-dir", str(out)]) == 0
    doc = json.loads((out / "tiny.summary.json").read_text())
    Draft202012Validator(schema_json("uqreplay.Summary")).validate(doc)
    block = next(iter(doc["predictors"].values()))
    assert block["calibrator"] == "offline-copula"
    assert block["scenarios"]["all"]["alphas"]["0.1"]["calibrator"] == "offline-copula"
    assert "offline" not in block["scenarios"]["all"]["alphas"]["0.1"]


@pytest.mark.parametrize(("args", "message"), [
    (["--online-gamma", "0"], "--online-gamma"),
    (["--online-method", "dtaci"], "--online-method"),
    (["--online-window-s", "-1"], "--online-window-s"),
])
def test_bad_online_options_are_usage_errors(tiny_log: Path, capsys, args: list[str], message: str) -> None:
    code = main([str(tiny_log), "--calibrator", "online", *args])
    assert code == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_online_summary_cell_matches_the_calibrator(drives: dict[str, Path]) -> None:
    """The summary's numbers are the calibrator's: rerun it through the library and compare one cell."""
    from replay.calibration.online import OnlineConfig
    from replay.config import ReadConfig
    from replay.pipeline import run
    from replay.pipeline.evaluate import CalibrationConfig
    from replay.pipeline.online import run_online
    from replay.reliability import RiskConfig

    res = run(drives["shifted"], ReadConfig(workers=1), CalibrationConfig(), RiskConfig.from_widths(4.5, 1.75, 0.8),
              work_dir=drives["dir"] / "lib")
    online = run_online(res, OnlineConfig(warmup_s=30.0, refresh_s=30.0))
    for key, oe in online.items():
        tr = oe.calibration.tracks["intersection"]
        cell = oe.cells[("intersection", 0.1)]
        a = oe.calibration.alphas.index(0.1)
        assert cell.coverage == pytest.approx(float(tr.covered[a].mean()))
        assert cell.n_online == tr.n and tr.n > 0
        q = tr.radii(a)
        finite = np.isfinite(q).all(axis=(1, 2))
        assert cell.n_infinite == int((~finite).sum())
        assert cell.mean_box_area_m2 == pytest.approx(float((4 * q[finite, :, 0] * q[finite, :, 1]).mean(axis=1).mean()))
