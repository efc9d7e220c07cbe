"""Smoke test of ``benchmarks/online.py``: its core on one short drive per kind; the recovery time on a
hand-made series. The drives make it slow (``-m slow``); the recovery rule runs in the default suite."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("online_bench", ROOT / "benchmarks" / "online.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["online_bench"] = mod
    spec.loader.exec_module(mod)
    return mod


def test_recovery_time(bench) -> None:
    s = 1_000_000_000
    t = np.arange(0, 200) * s
    cov = np.ones(200, bool)
    cov[100:130] = False  # a dip right after the shift at 90 s, over by about 160 s
    r = bench.recovery_s(t, cov, 0.9, 90 * s, 30 * s)
    assert 60 < r < 80
    assert bench.recovery_s(t, np.ones(200, bool), 0.9, 90 * s, 30 * s) == 0.0
    never = np.ones(200, bool)
    never[100:] = False
    assert math.isinf(bench.recovery_s(t, never, 0.9, 90 * s, 30 * s))


@pytest.mark.slow
def test_one_seed_runs_and_checks(bench, tmp_path: Path) -> None:
    records = bench.run_simulated([1], ("none", "predictor"), bench.METHODS, 120.0, 60.0, tmp_path, 1, True)
    rows = bench.summarise(records)
    assert len(records) == 2 * 2 * len(bench.METHODS) * len(bench.LABELS) * len(bench.ALPHAS)  # kinds x releases x ...
    for r in rows:
        assert r["coverage"] is None or 0.0 <= r["coverage"] <= 1.0
        if r["kind"] == "predictor" and r["method"] == "offline" and r["coverage_after"] is not None:
            assert "shortfall_after" in r
        if r["method"] != "offline" and r["coverage"] is not None:
            assert "check" in r
    pooled = [r for r in rows if r["label"] == "all" and r["kind"] == "predictor" and r["alpha"] == 0.1]
    by = {r["method"]: r for r in pooled}
    assert by["offline"]["coverage_after"] < 0.9  # the errors double: the shipped calibration under-covers after
    assert abs(by["pid"]["coverage"] - 0.9) < 0.05
