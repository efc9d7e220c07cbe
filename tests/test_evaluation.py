"""replay.pipeline.evaluate over float32 instances and row indices: the numbers of the float64 copies, less memory.

The aligned tables store float32; ``load_instances`` keeps it, and the evaluation indexes the held-out and
calibration sides instead of copying them, upcasting blocks of rows where it computes. Every result must be
the one of the float64 arrays and of the copied subsets, to the last bit.
"""

from __future__ import annotations

import dataclasses
import enum
import math

import numpy as np
import pytest

from replay import metrics
from replay.pipeline import evaluate as evaluation
from replay.config import ReadConfig
from replay.pipeline.evaluate import CalibrationConfig, Instances, evaluate, measure, point_metrics, reliability_by_scenario
from replay.io.store.aligned import iter_rows, read_columns, read_complete
from replay.pipeline import INSTANCE_COLUMNS, concat_instances, load_instances, run_alignment
from replay.reliability import RiskConfig
from replay.calibration import Method, calibrate_scenarios
from replay.errors import CalibrationError
from replay.model import SCENARIO_LABELS

FLOATS = ("err_sd_m", "pred_sd_m", "mode_prob", "pred_xy_m", "gt_xy_m")


def synthetic_instances(rng: np.random.Generator, n: int = 400, k: int = 3, t: int = 5, agents: int = 80) -> Instances:
    """Float32 instances with absent modes (NaN), four scenarios and ``agents`` split groups."""
    mask = rng.random((n, k)) < 0.75
    mask[:, 0] = True
    gt_sd = rng.normal(0.0, 2.0, (n, t, 2)).astype(np.float32)
    pred_sd = (gt_sd[:, None] + np.cumsum(rng.normal(0.0, 0.7, (n, k, t, 2)), axis=2)).astype(np.float32)
    pred_sd[~mask] = np.nan
    err = pred_sd - gt_sd[:, None]  # float32 arithmetic, as the store derives it
    gt_xy = rng.normal(0.0, 30.0, (n, t, 2)).astype(np.float32)
    pred_xy = (gt_xy[:, None] + rng.normal(0.0, 1.5, (n, k, t, 2))).astype(np.float32)
    pred_xy[~mask] = np.nan
    prob = np.where(mask, rng.random((n, k)), 0.0)
    prob = (prob / prob.sum(axis=1, keepdims=True)).astype(np.float32)
    return Instances(
        err_sd_m=err,
        pred_sd_m=pred_sd,
        mode_mask=mask,
        mode_prob=prob,
        pred_xy_m=pred_xy,
        gt_xy_m=gt_xy,
        scenario=rng.integers(0, 4, n).astype(np.int64),
        group=np.array([f"agent{i % agents}" for i in range(n)]),
        t0_ns=np.arange(n, dtype=np.int64),
    )


def as_float64(inst: Instances) -> Instances:
    return dataclasses.replace(inst, **{f: getattr(inst, f).astype(np.float64) for f in FLOATS})


def assert_same(a: object, b: object, path: str = "") -> None:
    """Exact equality of nested results: arrays and floats bit for bit (NaN equal to NaN)."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        assert a.shape == b.shape, path
        if a.dtype.kind in "fc" or b.dtype.kind in "fc":
            assert np.array_equal(a, b, equal_nan=True), path
        else:
            assert np.array_equal(a, b), path
    elif dataclasses.is_dataclass(a) and not isinstance(a, type):
        assert type(a) is type(b), path
        for f in dataclasses.fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
    elif isinstance(a, dict) or hasattr(a, "items"):
        assert list(a) == list(b), path
        for key in a:
            assert_same(a[key], b[key], f"{path}[{key!r}]")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and math.isnan(a):
        assert isinstance(b, float) and math.isnan(b), path
    elif isinstance(a, enum.Enum) or a is None or isinstance(a, (str, bool, int, float)):
        assert a == b, f"{path}: {a!r} != {b!r}"
    else:
        assert_same(dataclasses.asdict(a) if dataclasses.is_dataclass(a) else vars(a), vars(b), path)


@pytest.fixture(scope="module")
def inst() -> Instances:
    return synthetic_instances(np.random.default_rng(7))


CFG = CalibrationConfig(alphas=(0.3, 0.1), seed=3)


def test_evaluate_on_float32_equals_the_float64_path(inst: Instances) -> None:
    assert inst.err_sd_m.dtype == np.float32
    got = evaluate("p@1", 0.1, inst, CFG, RiskConfig())
    ref = evaluate("p@1", 0.1, as_float64(inst), CFG, RiskConfig())
    assert got.calibration == ref.calibration
    assert_same(got.intervals, ref.intervals)
    assert_same(got.points, ref.points)
    assert_same(got.mae_sd_m, ref.mae_sd_m)
    assert_same(got.reliability, ref.reliability)
    assert_same(got.reliability_raw, ref.reliability_raw)
    # Not vacuous: finite radii, covered and uncovered instances, finite union areas.
    iv = got.intervals[("all", 0.1)]
    assert iv.n_test > 50 and 0.0 < iv.joint_coverage < 1.0 and math.isfinite(iv.union_area_m2)


def test_row_indices_equal_copied_subsets(inst: Instances) -> None:
    ref = evaluate("p@1", 0.1, inst, CFG, RiskConfig())
    test_idx, cal_idx = ref.split.test_idx, ref.split.cal_idx
    assert_same(measure(inst, ref.calibration, rows=test_idx), measure(as_float64(inst).take(test_idx), ref.calibration))
    assert_same(point_metrics(inst, rows=test_idx), point_metrics(as_float64(inst).take(test_idx)))
    mae, fitted, raw = reliability_by_scenario(inst, ref.calibration, RiskConfig(), rows=cal_idx)
    mae_ref, fitted_ref, raw_ref = reliability_by_scenario(as_float64(inst).take(cal_idx), ref.calibration, RiskConfig())
    assert_same(mae, mae_ref)
    assert_same(fitted, fitted_ref)
    assert_same(raw, raw_ref)
    # The reliability MAE is the best-mode MAE of the copied float64 subset.
    sub = as_float64(inst).take(cal_idx)
    normal = sub.scenario == 0
    np.testing.assert_array_equal(mae["normal_driving"], metrics.best_mode_mae(sub.err_sd_m[normal], sub.mode_mask[normal]))


def test_small_blocks_do_not_change_the_results(inst: Instances, monkeypatch: pytest.MonkeyPatch) -> None:
    ref = evaluate("p@1", 0.1, as_float64(inst), CFG, RiskConfig())
    test_idx = ref.split.test_idx
    # Union areas as one call over each scenario's copied float64 instances.
    pred, mask, sc = (as_float64(inst).take(test_idx).__getattribute__(f) for f in ("pred_sd_m", "mode_mask", "scenario"))
    iv = ref.calibration.interval("roundabout", 0.3)
    one_call = float(np.mean(metrics.union_area_m2(pred[sc == 3], mask[sc == 3], iv.q_s_m, iv.q_d_m)))
    # Blocks of a few instances, and union row chunks (12 rows = 2.4 instances of T=5) cut inside instances.
    monkeypatch.setattr(evaluation, "BLOCK_ELEMENTS", 3 * 30)
    monkeypatch.setattr("replay.metrics.area._UNION_CHUNK", 12)
    got = evaluate("p@1", 0.1, inst, CFG, RiskConfig())
    assert_same(got.intervals, ref.intervals)
    assert_same(got.points, ref.points)
    assert_same(got.mae_sd_m, ref.mae_sd_m)
    assert got.intervals[("roundabout", 0.3)].union_area_m2 == one_call


def test_point_metrics_hand_example_in_float32() -> None:
    # Instance 0: mode 0 exact until a 3 m miss at the end, mode 1 1 m off all along (min-FDE mode 1).
    # Instance 1: one mode, 2.5 m off at the end (a miss).
    pred = np.array(
        [
            [[[0.0, 0.0], [3.0, 0.0]], [[1.0, 0.0], [1.0, 0.0]]],
            [[[0.0, 0.5], [0.0, 2.5]], [[np.nan, np.nan], [np.nan, np.nan]]],
        ],
        dtype=np.float32,
    )
    gt = np.zeros((2, 2, 2), dtype=np.float32)
    mask = np.array([[True, True], [True, False]])
    prob = np.array([[0.25, 0.75], [1.0, 0.0]], dtype=np.float32)
    inst = Instances(
        err_sd_m=np.zeros((2, 2, 2, 2), np.float32), pred_sd_m=np.zeros((2, 2, 2, 2), np.float32),
        mode_mask=mask, mode_prob=prob, pred_xy_m=pred, gt_xy_m=gt, scenario=np.array([0, 1]),
        group=np.array(["a", "b"]), t0_ns=np.array([0, 1]),
    )
    out = point_metrics(inst)
    assert (out["normal_driving"].min_ade_m, out["normal_driving"].min_fde_m) == (1.0, 1.0)
    assert (out["normal_driving"].miss_rate, out["normal_driving"].brier_min_fde) == (0.0, 1.0625)
    assert (out["lane_change"].min_ade_m, out["lane_change"].min_fde_m, out["lane_change"].miss_rate) == (1.5, 2.5, 1.0)
    assert out["all"].n == 2 and out["all"].min_fde_m == 1.75 and out["all"].miss_rate == 0.5
    assert out["intersection"].n == 0 and math.isnan(out["intersection"].min_ade_m)
    assert_same(out, point_metrics(as_float64(inst)))


# ----------------------------------------------------------------------------------------------------------
# Loading: float32 as stored, batch by batch
# ----------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory: pytest.TempPathFactory):
    from logs import tiny_messages
    from replay.io.native.writer import write_messages

    d = tmp_path_factory.mktemp("store")
    log = d / "tiny.mcap"
    write_messages(log, tiny_messages())
    al = run_alignment(log, ReadConfig(workers=1), work_dir=d)
    return next(iter(al.stores.values()))


def test_load_instances_keeps_the_stored_float32(tiny_store) -> None:
    inst = load_instances(tiny_store)
    ref = read_columns(tiny_store, INSTANCE_COLUMNS)  # the stored values, complete rows
    assert inst.n == ref["t0_ns"].shape[0] > 0
    for name in FLOATS:
        arr = getattr(inst, name)
        assert arr.dtype == np.float32, name
        assert np.array_equal(arr, ref[name], equal_nan=True), name
    n, k, t, _ = inst.pred_sd_m.shape
    assert inst.err_sd_m.shape == inst.pred_xy_m.shape == (n, k, t, 2) and inst.gt_xy_m.shape == (n, t, 2)
    assert inst.mode_mask.dtype == bool and inst.scenario.dtype == np.int64 and inst.t0_ns.dtype == np.int64
    np.testing.assert_array_equal(inst.group, ref["agent_id"])
    assert (load_instances(tiny_store, group_prefix="0:x").group == "0:x").all()


def test_read_complete_equals_read_columns_in_any_batch_size(tiny_store) -> None:
    ref = read_columns(tiny_store, INSTANCE_COLUMNS)
    for batch_size in (1, 7, 4096):
        got = read_complete(tiny_store, INSTANCE_COLUMNS, batch_size=batch_size)
        assert list(got) == list(INSTANCE_COLUMNS)
        for name in INSTANCE_COLUMNS:
            assert got[name].dtype == ref[name].dtype, name
            assert np.array_equal(got[name], ref[name], equal_nan=got[name].dtype.kind == "f"), name


def test_rows_come_in_batches_of_the_asked_size_across_the_files_record_batches(tmp_path) -> None:
    """The table's record batches (one per written batch) are cut and joined: every batch but the last has
    exactly batch_size rows, and together they are the whole table in order."""
    import pyarrow as pa
    import pyarrow.ipc as ipc
    from logs import tiny_messages

    from replay.io.native.writer import write_messages

    log = tmp_path / "tiny.mcap"
    write_messages(log, tiny_messages())
    store = next(iter(run_alignment(log, ReadConfig(workers=1, batch_messages=2), work_dir=tmp_path).stores.values()))
    with pa.OSFile(str(store)) as f:
        sizes = [ipc.open_file(f).get_batch(i).num_rows for i in range(ipc.open_file(f).num_record_batches)]
    assert len(sizes) > 3  # several record batches per file, to be cut and joined
    cols = ["t0_ns", "agent_id", "err_sd_m", "pred_xy_m", "completeness"]
    whole = read_columns(store, cols, filter_complete=False)
    n = whole["t0_ns"].size
    for size in (5, 7, n + 3):
        got = list(iter_rows(store, cols, batch_size=size))
        assert [b["t0_ns"].size for b in got] == [size] * (n // size) + ([n % size] if n % size else [])
        for c in cols:
            joined = np.concatenate([b[c] for b in got])
            assert np.array_equal(joined, whole[c], equal_nan=joined.dtype.kind == "f"), c


def test_concat_instances_keeps_dtypes_and_order(inst: Instances) -> None:
    a, b = inst.take(np.arange(0, 10)), inst.take(np.arange(10, 25))
    both = concat_instances([a, b])
    assert both.n == 25 and both.err_sd_m.dtype == np.float32
    assert_same(both, inst.take(np.arange(25)))
    assert concat_instances([a]) is a  # one part: no copy


@pytest.fixture(scope="module")
def demo_store(demo_log, tmp_path_factory: pytest.TempPathFactory):
    """One predictor's table of the demo log, written in small record batches (many per file)."""
    d = tmp_path_factory.mktemp("demo_store")
    al = run_alignment(demo_log, ReadConfig(workers=1, batch_messages=16), work_dir=d)
    return al.stores["simnet@v1"]


def test_lazy_columns_read_the_rows_they_are_indexed_with(demo_store) -> None:
    """CompleteRows gives, for any rows in any order (integer arrays, boolean masks, slices), the values of
    read_complete: the same dtype and bits, err_sd_m derived the same way; bad keys name the column."""
    from replay.io.store.aligned import CompleteRows

    ref = read_complete(demo_store, ["err_sd_m", "pred_sd_m", "pred_xy_m", "gt_xy_m"])
    rows = CompleteRows(demo_store)
    n = rows.n
    assert n == ref["err_sd_m"].shape[0] > 2000
    rng = np.random.default_rng(0)
    keys = [rng.permutation(n)[:700], np.sort(rng.choice(n, 900, replace=False)), np.arange(n) % 3 == 0, slice(5, n, 7),
            np.array([n - 1, 0, n - 1])]
    for name, want in ref.items():
        col = rows.column(name)
        assert col.shape == want.shape and col.dtype == want.dtype == np.float32 and col.ndim == want.ndim
        for key in keys:
            got = col[key]
            assert got.dtype == np.float32
            np.testing.assert_array_equal(got.view(np.uint32), want[key].view(np.uint32), err_msg=name)
    with pytest.raises(TypeError, match="err_sd_m: rows are read by"):
        rows.column("err_sd_m")[np.zeros((2, 2), np.int64)]
    with pytest.raises(KeyError, match="scenario"):
        rows.column("scenario")


def test_lazy_instances_evaluate_as_the_loaded_ones(demo_store) -> None:
    """The main job's lazy instances (the big arrays read block by block) give the evaluation of the arrays
    in memory, bit for bit: radii, held-out metrics, point metrics, MAE and the reliability fits."""
    eager = load_instances(demo_store)
    lazy = load_instances(demo_store, lazy=True)
    assert not isinstance(lazy.err_sd_m, np.ndarray) and isinstance(eager.err_sd_m, np.ndarray)
    for name in ("mode_mask", "mode_prob", "scenario", "group", "t0_ns"):
        np.testing.assert_array_equal(getattr(lazy, name), getattr(eager, name), err_msg=name)
    cfg = CalibrationConfig(alphas=(0.2, 0.1))
    a = evaluate("simnet@v1", 0.1, eager, cfg, RiskConfig())
    b = evaluate("simnet@v1", 0.1, lazy, cfg, RiskConfig())
    assert a.intervals and a.points
    assert_same(a, b)


# ----------------------------------------------------------------------------------------------------------
# Held-out coverage per unit, no band without a guarantee, repeated splits
# ----------------------------------------------------------------------------------------------------------


def test_measure_reports_the_coverage_of_the_guarantee_per_test_unit(inst: Instances) -> None:
    from replay.calibration import Coverage

    ev = evaluate("p@1", 0.1, inst, CFG, RiskConfig())
    test = ev.split.test_idx
    iv = ev.calibration.interval("all", 0.1)
    covered = metrics.joint_covered(inst.err_sd_m[test], inst.mode_mask[test], iv.q_s_m, iv.q_d_m)
    groups = inst.group[test]
    units = np.unique(groups)
    frac = np.array([covered[groups == u].mean() for u in units])  # per test unit, by hand
    whole = np.array([covered[groups == u].all() for u in units])
    for coverage in Coverage:
        im = measure(inst, ev.calibration, rows=test, coverage=coverage, seed=3)[("all", 0.1)]
        expected = frac.mean() if coverage is Coverage.INSTANCE else whole.mean()
        assert im.coverage == pytest.approx(expected, abs=1e-12)
        assert im.instance_coverage == pytest.approx(covered.mean(), abs=1e-12) == im.joint_coverage
        assert im.agent_coverage == pytest.approx(whole.mean(), abs=1e-12)
        assert (im.n_units_test, im.n_test) == (units.size, test.size)
        lo, hi = im.coverage_ci_95
        assert lo <= im.coverage <= hi and hi - lo > 0
    # the evaluation reports the coverage its calibration was ranked for
    assert ev.intervals[("all", 0.1)].coverage == pytest.approx(frac.mean(), abs=1e-12)
    assert ev.coverage_target is Coverage.INSTANCE


def test_a_cell_without_a_band_reports_no_coverage_unless_fallback_draws_the_pooled_one(inst: Instances) -> None:
    # 80 agents over four classes: 13-16 D2 units per class, fewer than the 19 the rank needs at alpha 0.05:
    # every class is insufficient there; the pooled cell is ok.
    cfg = dataclasses.replace(CFG, alphas=(0.3, 0.05))
    none = evaluate("p@1", 0.1, inst, cfg, RiskConfig())
    pooled = evaluate("p@1", 0.1, inst, dataclasses.replace(cfg, fallback=True), RiskConfig())
    insufficient = [k for k in none.intervals if none.calibration.interval(*k).status.value == "insufficient_data"]
    assert len(insufficient) == 4 and all(alpha == 0.05 and label != "all" for label, alpha in insufficient)
    for key in insufficient:
        im, fb = none.intervals[key], pooled.intervals[key]
        assert (im.coverage, im.instance_coverage, im.agent_coverage, im.coverage_ci_95) == (None, None, None, None)
        assert math.isnan(im.joint_coverage) and im.union_area_m2 == math.inf and not im.fallback
        assert im.n_test > 0 and im.n_units_test > 0  # there are test instances, but no band to measure
        assert none.calibration.interval(*key).guarantee.value == "none"
        # --fallback pooled: the pooled band is drawn and measured, labelled fallback, still no guarantee
        assert fb.fallback and fb.status == "insufficient_data" and fb.coverage is not None
        assert math.isfinite(fb.union_area_m2)
        assert pooled.calibration.interval(*key).guarantee.value == "none"
        assert pooled.calibration.config["fallback"] == "pooled" and none.calibration.config["fallback"] == "none"
    for key in set(none.intervals) - set(insufficient):  # ok cells are the same either way
        assert_same(none.intervals[key], pooled.intervals[key])


def test_measure_without_union_areas_skips_them(inst: Instances, monkeypatch: pytest.MonkeyPatch) -> None:
    ev = evaluate("p@1", 0.1, inst, CFG, RiskConfig())
    full = measure(inst, ev.calibration, rows=ev.split.test_idx, seed=3)

    def fail(*args, **kwargs):
        raise AssertionError("union areas computed with union=False")

    monkeypatch.setattr(metrics, "union_area_m2", fail)
    fast = measure(inst, ev.calibration, rows=ev.split.test_idx, seed=3, union=False)
    for key, im in full.items():
        got = fast[key]
        assert_same(dataclasses.replace(got, union_area_m2=0.0), dataclasses.replace(im, union_area_m2=0.0))
        iv = ev.calibration.interval(*key)
        assert (got.union_area_m2 == math.inf) if not iv.is_finite else math.isnan(got.union_area_m2)


def test_a_class_without_test_instances_has_no_union_area(inst: Instances) -> None:
    ev = evaluate("p@1", 0.1, inst, CFG, RiskConfig())
    rows = ev.split.test_idx[inst.scenario[ev.split.test_idx] != 2]  # no intersection among the held-out rows
    im = measure(inst, ev.calibration, rows=rows)[("intersection", 0.3)]
    assert im.n_test == 0 and im.n_units_test == 0 and im.coverage is None
    assert math.isnan(im.union_area_m2)  # nothing measured: not an infinite area


def test_a_saved_calibration_is_measured_against_the_target_and_unit_it_records(inst: Instances, tmp_path) -> None:
    """``uqreplay LOG --calibration FILE``: the held-out coverage is the one the file's calibration was ranked for
    (its coverage target and, with logs as units, the log as one unit), whatever this run's ``--coverage``."""
    from replay.calibration import CalibrationFile, CalibrationSet, Coverage
    from replay.io.calibration_file import load_calibration, save_calibration

    ranked = evaluate("p@1", 0.1, inst, dataclasses.replace(CFG, coverage=Coverage.AGENT), RiskConfig()).calibration
    path = tmp_path / "cal.json"
    save_calibration(path, CalibrationFile({"p@1": ranked}))
    saved = load_calibration(path).get("p@1")
    assert saved.config["coverage"] == "agent" and saved.interval("all", 0.3).coverage is Coverage.AGENT
    applied = evaluate("p@1", 0.1, inst, CFG, RiskConfig(), saved=saved)  # CFG asks for instance coverage
    assert applied.applied and applied.coverage_target is Coverage.AGENT
    iv = saved.interval("all", 0.3)
    covered = metrics.joint_covered(inst.err_sd_m, inst.mode_mask, iv.q_s_m, iv.q_d_m)
    units = np.unique(inst.group)
    whole = np.array([covered[inst.group == u].all() for u in units])
    frac = np.array([covered[inst.group == u].mean() for u in units])
    im = applied.intervals[("all", 0.3)]
    assert im.coverage == pytest.approx(whole.mean(), abs=1e-12) and im.n_units_test == units.size
    assert not np.isclose(whole.mean(), frac.mean())  # the two targets differ here, so the test can fail

    # ranked over logs: the log is one held-out unit, its coverage the fraction of its predictions covered
    by_log = CalibrationSet(**{**{f: getattr(ranked, f) for f in ("predictor", "step_s", "n_steps", "method", "alphas")},
                               "intervals": evaluate("p@1", 0.1, inst, CFG, RiskConfig()).calibration.intervals,
                               "config": {"split_unit": "log", "coverage": "instance"}})
    applied = evaluate("p@1", 0.1, inst, dataclasses.replace(CFG, coverage=Coverage.AGENT), RiskConfig(), saved=by_log,
                       provenance={"logs": ["drive.mcap"]})
    iv = by_log.interval("all", 0.3)
    im = applied.intervals[("all", 0.3)]
    assert applied.coverage_target is Coverage.INSTANCE
    assert (im.n_units_test, im.coverage_ci_95) == (1, None)  # one unit: no bootstrap interval
    expected = metrics.joint_covered(inst.err_sd_m, inst.mode_mask, iv.q_s_m, iv.q_d_m).mean()
    assert im.coverage == pytest.approx(expected, abs=1e-12) == im.instance_coverage


def test_repeats_count_fallback_splits_instead_of_their_coverage(inst: Instances) -> None:
    """--repeats with --fallback pooled: a split where a class fell back to the pooled radii is not that class's
    realized coverage. At alpha 0.07 (14 D2 units needed) intersection has 13 D2 units on seeds 3 and 5 and 14-17
    on seeds 4, 6 and 7: its figures are those of the three ok splits, and the two others are counted."""
    cfg = dataclasses.replace(CFG, alphas=(0.3, 0.07), fallback=True)
    rep = evaluate("p@1", 0.1, inst, dataclasses.replace(cfg, repeats=5), RiskConfig())
    covs, areas, fell = [], [], 0
    for seed in range(cfg.seed, cfg.seed + 5):
        ev = evaluate("p@1", 0.1, inst, dataclasses.replace(cfg, seed=seed), RiskConfig())
        iv, im = ev.calibration.interval("intersection", 0.07), ev.intervals[("intersection", 0.07)]
        if iv.fallback:
            fell += 1
            assert im.coverage is not None  # the pooled band is drawn and measured in that split's own outputs
        else:
            covs.append(im.coverage)
            areas.append(im.mean_box_area_m2)
    assert fell == 2 and len(covs) == 3
    r = rep.repeats[("intersection", 0.07)]
    assert (r.n, r.n_fallback, r.fraction_ok) == (5, 2, pytest.approx(0.6))
    assert r.coverage_mean == pytest.approx(float(np.mean(covs)), abs=1e-12)
    assert r.area_mean_m2 == pytest.approx(float(np.mean(areas)), rel=1e-12)
    # without the fallback the ok splits, and so the figures, are the same; nothing fell back
    plain = evaluate("p@1", 0.1, inst, dataclasses.replace(cfg, fallback=False, repeats=5), RiskConfig())
    q = plain.repeats[("intersection", 0.07)]
    assert q.n_fallback == 0 and (q.coverage_mean, q.area_mean_m2, q.fraction_ok) == (
        r.coverage_mean, r.area_mean_m2, r.fraction_ok)
    assert rep.repeats[("all", 0.07)].n_fallback == 0


def test_repeats_summarise_what_one_split_can_do_and_keep_the_first_seed(inst: Instances) -> None:
    one = evaluate("p@1", 0.1, inst, CFG, RiskConfig())
    rep = evaluate("p@1", 0.1, inst, dataclasses.replace(CFG, repeats=5), RiskConfig())
    assert rep.calibration == one.calibration  # the outputs keep seed S
    assert_same(rep.intervals, one.intervals)
    assert not one.repeats and set(rep.repeats) == set(one.intervals)
    for key, r in rep.repeats.items():
        assert r.n == 5 and 0.0 <= r.fraction_ok <= 1.0
        if r.coverage_mean is not None:
            assert r.coverage_p05 <= r.coverage_mean <= r.coverage_p95
    # the pooled cell at 0.3 is ok in every split; its mean is the mean of the five splits' coverages
    covs = []
    for seed in range(CFG.seed, CFG.seed + 5):
        ev = evaluate("p@1", 0.1, inst, dataclasses.replace(CFG, seed=seed), RiskConfig())
        covs.append(ev.intervals[("all", 0.3)].coverage)
    r = rep.repeats[("all", 0.3)]
    assert r.fraction_ok == 1.0 and r.coverage_mean == pytest.approx(float(np.mean(covs)), abs=1e-12)
    assert r.coverage_p05 == pytest.approx(float(np.quantile(covs, 0.05)), abs=1e-12)


# ----------------------------------------------------------------------------------------------------------
# Work shared between the stages: one read of the calibration rows' best modes, columns read together
# ----------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", [Method.COPULA, Method.BONFERRONI])
def test_calibration_on_the_shared_best_modes_equals_its_own_scoring(inst: Instances, method: Method) -> None:
    """The evaluation's one pass over the calibration rows (their best mode's |err|, which the discriminator reads
    too) gives calibrate_scenarios the scores it would compute: the same radii bit for bit; scores that do not fit
    the rows are refused."""
    cfg = CalibrationConfig(alphas=(0.3, 0.1), method=method)
    split, shared, best = evaluation._calibrate_split(inst, cfg, 4)
    own_split, own = evaluation._split_and_calibrate(inst, cfg, 4)
    np.testing.assert_array_equal(split.cal_idx, own_split.cal_idx)
    assert best.shape == (split.cal_idx.size, 5, 2) and best.dtype == np.float32
    np.testing.assert_array_equal(best, evaluation.best_abs_err(as_float64(inst), split.cal_idx))
    assert list(shared) == list(own) and len(shared) == 10
    assert_same(shared, own)
    args = (inst.err_sd_m, inst.mode_mask, inst.scenario, list(SCENARIO_LABELS), split.d1_idx, split.d2_idx, [0.1], method)
    with pytest.raises(CalibrationError, match=r"scores: D1's must be \(\d+, 5, 2\)"):
        calibrate_scenarios(*args, units=inst.group, scores=(np.zeros((3, 5, 2)), None))
    if method is Method.BONFERRONI:
        with pytest.raises(CalibrationError, match="scores: D2's must be .* for bonferroni"):
            calibrate_scenarios(*args, units=inst.group, scores=(np.zeros((split.d1_idx.size, 5, 2)), None))


def test_columns_read_together_equal_the_columns_read_apart(demo_store) -> None:
    """err_sd_m and pred_sd_m read together (pred_sd_m read once) give the values of each read alone, in the order
    of any rows; the evaluation's take reads plain arrays by indexing."""
    from replay.io.store.aligned import CompleteRows

    rows = CompleteRows(demo_store)
    err, pred, gt_xy = rows.column("err_sd_m"), rows.column("pred_sd_m"), rows.column("gt_xy_m")
    idx = np.random.default_rng(1).permutation(rows.n)[:900]
    got = err.take_together(idx, pred, gt_xy)
    for col, values in zip((err, pred, gt_xy), got):
        assert values.dtype == np.float32 and values.shape == (900, *col.shape[1:])
        np.testing.assert_array_equal(values.view(np.uint32), col[idx].view(np.uint32), err_msg=col.name)
    a, b = evaluation._take(idx, err, pred)
    np.testing.assert_array_equal(a.view(np.uint32), err[idx].view(np.uint32))
    plain = np.arange(12.0).reshape(6, 2)
    np.testing.assert_array_equal(evaluation._take(np.array([4, 1]), plain, err)[0], plain[[4, 1]])
