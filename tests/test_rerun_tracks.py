"""The recording's track boxes drawn from a bounded stream of the stored track rows: the same columns as from the
whole tracks, batch by batch, and the overview (agents, times, extent) equal to the whole tracks' own."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from replay.config import ReadConfig
from replay.export.rerun import tracks as rrd_tracks
from replay.export.rerun.config import RrdConfig
from replay.export.rerun.lane_map import map_bounds
from replay.io.log import read_log
from replay.io.track_source import TrackSource
from replay.model import TrackOverview

DEMO = Path(__file__).resolve().parent.parent / "sample_logs" / "demo.mcap"


class _Spy:
    """A recording stream that keeps what it is sent, as plain values."""

    def __init__(self) -> None:
        self.columns: list[tuple[str, list, dict[str, list]]] = []
        self.static: list[str] = []

    def send_columns(self, path: str, indexes: list, columns) -> None:  # noqa: ANN001
        cols = {str(c.component_descriptor()): c.as_arrow_array().to_pylist() for c in columns}
        self.columns.append((path, indexes[0].as_arrow_array().to_pylist(), cols))

    def log(self, path: str, *_args, **_kwargs) -> None:  # noqa: ANN002, ANN003
        self.static.append(path)


@pytest.fixture(scope="module", params=[1, 2], ids=["one-process", "two-processes"])
def sources(request: pytest.FixtureRequest) -> tuple[TrackSource, TrackSource]:
    """The demo's tracks as the main job has them (spilled rows, read by time), and the same whole in memory."""
    if not DEMO.exists():
        pytest.skip("sample_logs/demo.mcap is absent")
    streamed = read_log(DEMO, ReadConfig(workers=request.param)).track_source
    full = read_log(DEMO, ReadConfig(workers=request.param)).track_source.full()
    return streamed, TrackSource(lambda: full)


def test_overview_equals_the_whole_tracks(sources: tuple[TrackSource, TrackSource]) -> None:
    streamed, whole = sources
    ov, ref = streamed.overview(), TrackOverview.of(whole.full())
    assert streamed._full is None  # the overview built no whole tracks
    assert ov.num_agents == ref.num_agents > 100
    np.testing.assert_array_equal(ov.agent_ids, ref.agent_ids)
    np.testing.assert_array_equal(ov.category, ref.category)
    np.testing.assert_array_equal(ov.is_ego, ref.is_ego)
    np.testing.assert_array_equal(ov.size_m, ref.size_m)
    np.testing.assert_array_equal(ov.times_ns, ref.times_ns)
    np.testing.assert_array_equal(ov.xy_lo, ref.xy_lo)
    np.testing.assert_array_equal(ov.xy_hi, ref.xy_hi)
    assert map_bounds(None, ov, True) == map_bounds(None, ref, True)


def test_at_times_gives_exactly_those_rows(sources: tuple[TrackSource, TrackSource]) -> None:
    streamed, whole = sources
    full = whole.full()
    times = np.unique(full.t_ns)[5::9][:400]
    got = streamed.at_times(times)
    keep = np.isin(full.t_ns, times)
    assert got.t_ns.size == int(keep.sum()) > 0
    np.testing.assert_array_equal(got.agent_index, full.agent_index[keep])
    np.testing.assert_array_equal(got.t_ns, full.t_ns[keep])
    np.testing.assert_array_equal(got.xy_m, full.xy_m[keep])
    np.testing.assert_array_equal(got.heading_rad, full.heading_rad[keep])
    assert streamed._full is None


def test_boxes_match_the_whole_tracks_batch_by_batch(sources: tuple[TrackSource, TrackSource], monkeypatch: pytest.MonkeyPatch) -> None:
    """Small batches, and only agents first seen late: the first batches of ``agents`` have no box, and still get
    their empty rows (sent once the first box comes), exactly as from the whole tracks."""
    streamed, whole = sources
    full = whole.full()
    monkeypatch.setattr(rrd_tracks, "TRACK_TIMES_PER_SEND", 300)
    first_seen = full.t_ns[full.offsets[:-1][np.diff(full.offsets) > 0]]
    late = full.agent_ids[np.diff(full.offsets) > 0][first_seen > np.quantile(full.t_ns, 0.5)]
    cfg = RrdConfig(agents=tuple(late[:5].tolist()), track_stride=3)
    a, b = _Spy(), _Spy()
    stats_a = rrd_tracks._log_tracks(a, streamed, cfg)
    stats_b = rrd_tracks._log_tracks(b, whole, cfg)
    assert stats_a == stats_b
    assert streamed._full is None
    key = lambda c: (c[0], c[1][0])  # noqa: E731 (the order across entities is free)
    assert sorted(a.columns, key=key) == sorted(b.columns, key=key)
    assert sorted(a.static) == sorted(b.static) == ["agents", "agents/ego"]
    selected = np.unique(full.t_ns)[::3]
    agents = [c for c in a.columns if c[0] == "agents"]
    sent_times = np.concatenate([np.array(c[1], dtype="datetime64[ns]").astype(np.int64) for c in agents])
    np.testing.assert_array_equal(np.sort(sent_times), selected)  # a row at every selected time, each once
    first = min(agents, key=lambda c: c[1][0])
    assert all(len(v) == 0 for v in next(iter(first[2].values())))  # the first batch: empty rows only
    shown = np.isin(full.agent_ids[full.agent_index], late[:5]) & np.isin(full.t_ns, selected)
    assert stats_a["boxes"] == int(shown.sum()) + int((full.is_ego[full.agent_index] & np.isin(full.t_ns, selected)).sum())


def test_no_box_no_entity(sources: tuple[TrackSource, TrackSource]) -> None:
    """An agent filter that matches nobody: no ``agents`` column and no style for it; the ego is drawn."""
    streamed, _ = sources
    spy = _Spy()
    rrd_tracks._log_tracks(spy, streamed, RrdConfig(agents=("no-such-agent",)))
    assert {c[0] for c in spy.columns} == {"agents/ego"}
    assert spy.static == ["agents/ego"]


def test_the_main_job_never_builds_the_whole_tracks(tmp_path: Path) -> None:
    """The table's agent count, the summary and the recording take what they need from the stored rows: the main
    job ends with the whole tracks never built (they grew the job's peak with the log)."""
    if not DEMO.exists():
        pytest.skip("sample_logs/demo.mcap is absent")
    from replay.pipeline.evaluate import CalibrationConfig
    from replay.pipeline.main_job import MainJobOptions, main_job
    from replay.reliability import RiskConfig

    result = main_job(MainJobOptions(log=DEMO, out_dir=tmp_path, read=ReadConfig(), calibration=CalibrationConfig(),
                                     risk=RiskConfig(), write_mcap=False))
    source = result.alignment.contents.track_source
    assert source._full is None
    ov = source.overview()
    summary = json.loads((tmp_path / "demo.summary.json").read_text())
    assert summary["input"]["agents"] == ov.num_agents == 582  # the demo's agents, ego included
    assert (tmp_path / "demo.rrd").stat().st_size > 1_000_000
