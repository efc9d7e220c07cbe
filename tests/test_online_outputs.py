"""The online calibrator in the outputs: ``/uq/intervals`` names the online rule and carries the radii in force at
each frame (those of the calibrator, instance for instance), and the recording holds, per class, alpha_t, the
radii at a few horizons and the rolling and cumulative coverage, with a tab per class."""

from __future__ import annotations

import base64
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import orjson
import pytest
from jsonschema import Draft202012Validator
from mcap.reader import make_reader

from replay.calibration.online import OnlineConfig
from replay.config import ReadConfig
from replay.export.mcap import write_annotated_mcap
from replay.export.rerun import RrdConfig, entity, write_rrd
from replay.export.rerun.online import horizon_steps
from replay.io.native.writer import write_native_log
from replay.io.schemas import schema_json
from replay.pipeline import run
from replay.pipeline.evaluate import CalibrationConfig
from replay.pipeline.instances import load_instances
from replay.pipeline.online import run_online
from replay.reliability import RiskConfig
from replay.sim import SimConfig, simulate

RERUN = Path(sys.executable).parent / "rerun"


@pytest.fixture(scope="module")
def online_run(tmp_path_factory: pytest.TempPathFactory) -> dict:
    d = tmp_path_factory.mktemp("online_out")
    log = d / "drive.mcap"
    write_native_log(log, simulate(SimConfig(seed=5, duration_s=120.0, shift="predictor", shift_at_s=60.0)))
    result = run(log, ReadConfig(workers=1), CalibrationConfig(), RiskConfig.from_widths(4.5, 1.75, 0.8), work_dir=d / "w")
    run_online(result, OnlineConfig(method="aci", warmup_s=20.0, refresh_s=20.0))
    mcap_out, rrd_out = d / "drive.uq.mcap", d / "drive.rrd"
    counts = write_annotated_mcap(log, result, mcap_out, alpha=0.1)
    stats = write_rrd(log, result, rrd_out, RrdConfig(alpha=0.1))
    end = max(int(s.t0_ns.max()) for s in (load_instances(st) for st in result.alignment.stores.values()))
    return {"log": log, "result": result, "mcap": mcap_out, "rrd": rrd_out, "counts": counts, "stats": stats,
            "end_ns": end + 8_000_000_000}


def _intervals(path: Path) -> list[dict]:
    with path.open("rb") as f:
        return [orjson.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/uq/intervals"])]


def _no_duplicate_keys(pairs: list) -> dict:
    keys = [k for k, _ in pairs]
    assert len(keys) == len(set(keys)), keys  # one entry per class: the offline and online radii never share a frame
    return dict(pairs)


def _unpack(p: dict) -> np.ndarray:
    return np.frombuffer(base64.b64decode(p["data"]), "<f4").reshape(p["shape"])


def test_intervals_name_the_online_rule_and_validate(online_run: dict) -> None:
    msgs = _intervals(online_run["mcap"])
    assert len(msgs) == online_run["counts"]["/uq/intervals"]
    validator = Draft202012Validator(schema_json("uqreplay.PredictionIntervals"))
    calibrators = set()
    with online_run["mcap"].open("rb") as f:
        for _, _, raw in make_reader(f).iter_messages(topics=["/uq/intervals"]):
            json.loads(raw.data, object_pairs_hook=_no_duplicate_keys)
    for m in msgs:
        assert m["method"] == "online-aci"
        errors = sorted(validator.iter_errors(m), key=str)
        assert not errors, errors[0]
        calibrators |= {e["calibrator"] for e in m["scenarios"].values()}
        assert {a["scenario"] for a in m["agents"]} == set(m["scenarios"])
    # predictions before the warm-up carry the offline radii, and say so; the rest the online ones
    assert calibrators == {"online-aci", "offline-copula"}


def test_interval_radii_are_the_radii_in_force(online_run: dict) -> None:
    """Per class and frame, the packed radii are the calibrator's for that class's instances at the frame (float32
    of them), and they change over the drive as outcomes arrive."""
    result = online_run["result"]
    key = "simnet@v1"
    ev = result.evaluations[key]
    inst = load_instances(result.alignment.stores[key])
    cal = ev.online.calibration
    a = cal.alphas.index(0.1)
    labels = ("normal_driving", "lane_change", "intersection", "roundabout")
    expected = {}
    for code, label in enumerate(labels):
        tr = cal.tracks[label]
        q = tr.radii(a)
        for p, row in enumerate(tr.rows.tolist()):
            expected[(str(inst.group[row]), int(inst.t0_ns[row]))] = q[p]
    checked, distinct = 0, set()
    for m in _intervals(online_run["mcap"]):
        if m["predictor"] != key:
            continue
        for ag in m["agents"]:
            entry = m["scenarios"][ag["scenario"]]
            if entry["calibrator"] != "online-aci" or not entry["finite"]:
                continue
            q = expected.get((ag["id"], m["stamp_ns"]))
            if q is None:  # an incomplete prediction: drawn with the region in force, not scored
                continue
            np.testing.assert_array_equal(_unpack(entry["q_s_m"]), q[:, 0].astype(np.float32))
            np.testing.assert_array_equal(_unpack(entry["q_d_m"]), q[:, 1].astype(np.float32))
            assert entry["guarantee"] == "long_run" and entry["reason"] is None
            distinct.add(float(_unpack(entry["q_s_m"])[-1]))
            checked += 1
    assert checked > 200 and len(distinct) > 8  # the radii move with the rank as outcomes arrive


def test_every_agent_of_a_class_has_the_radii_in_force_at_its_frame(online_run: dict) -> None:
    """Complete or not, the agents of one class in one frame share the region in force then (the incomplete ones
    at the end of the drive included: they are not scored, but drawn): the frame's class entry is every agent's,
    checked against the calibrator's radii of each scored agent."""
    result = online_run["result"]
    incomplete_drawn = 0
    for key, ev in result.evaluations.items():
        inst = load_instances(result.alignment.stores[key])
        cal = ev.online.calibration
        a = cal.alphas.index(0.1)
        radii = {}
        for label, tr in cal.tracks.items():
            q = tr.radii(a)
            for p, row in enumerate(tr.rows.tolist()):
                radii[(label, str(inst.group[row]), int(inst.t0_ns[row]))] = q[p]
        for m in _intervals(online_run["mcap"]):
            if m["predictor"] != key:
                continue
            for ag in m["agents"]:
                entry = m["scenarios"][ag["scenario"]]
                q = radii.get((ag["scenario"], ag["id"], m["stamp_ns"]))
                if entry["calibrator"] != "online-aci" or not entry["finite"] or q is None:
                    continue
                np.testing.assert_array_equal(_unpack(entry["q_s_m"]), q[:, 0].astype(np.float32))
            if m["stamp_ns"] > online_run["end_ns"] - 8_000_000_000 and any(
                    e["calibrator"] == "online-aci" and e["finite"] for e in m["scenarios"].values()):
                incomplete_drawn += 1
    assert incomplete_drawn > 0


def _rerun(*args: str) -> str:
    if not RERUN.exists():
        pytest.skip("the rerun CLI (shipped with rerun-sdk) is not installed")
    proc = subprocess.run([str(RERUN), *args], capture_output=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr.decode(errors="replace")[-2000:]
    return (proc.stdout + proc.stderr).decode(errors="replace")


def test_recording_holds_the_online_series(online_run: dict) -> None:
    assert "1 file verified" in _rerun("rrd", "verify", str(online_run["rrd"]))
    entities = set(re.findall(r" - (/\S+) - ", _rerun("rrd", "print", str(online_run["rrd"]))))
    result = online_run["result"]
    for key, ev in result.evaluations.items():
        assert online_run["stats"]["predictors"][key]["online_points"] > 0
        names = [n for n, _ in horizon_steps(ev.calibration.n_steps, ev.step_s, 1)]
        assert names == ["1s", "3s", "8s"]
        for label in ("normal_driving", "lane_change", "intersection", "roundabout", "all"):
            if ev.online.calibration.tracks[label].n == 0:
                continue
            want = {entity("online", key, label, "alpha_t"), entity("online", key, label, "alpha_target")}
            want |= {entity("online", key, label, "coverage", n) for n in ("cumulative", "rolling", "target")}
            want |= {entity("online", key, label, d, h) for d in ("q_s", "q_d") for h in names}
            assert not want - entities, sorted(want - entities)


def test_offline_run_has_no_online_entities(tmp_path: Path, online_run: dict) -> None:
    from dataclasses import replace

    result = online_run["result"]
    plain = replace(result, evaluations={k: replace(e, online=None) for k, e in result.evaluations.items()})
    out = tmp_path / "plain.rrd"
    write_rrd(online_run["log"], plain, out, RrdConfig(alpha=0.1))
    assert "/online/" not in _rerun("rrd", "print", str(out))
    assert write_rrd(online_run["log"], plain, tmp_path / "again.rrd", RrdConfig(alpha=0.1))["recording_id"] != online_run["stats"]["recording_id"]
