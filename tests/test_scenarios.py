"""Scenario taxonomy: tag names to classes, priority, agent-specific and scene-wide tags, overrides."""

from __future__ import annotations

import numpy as np
import pytest

from replay.errors import ConfigError
from replay.model import ScenarioClass, ScenarioTags
from replay.scenarios import ScenarioMap, classes_from_tags

C = ScenarioClass


@pytest.mark.parametrize("name,cls", [
    ("changing_lane_to_left", C.LANE_CHANGE),
    ("changing_lane_with_lead", C.LANE_CHANGE),
    ("starting_left_turn", C.INTERSECTION),
    ("starting_right_turn", C.INTERSECTION),
    ("starting_straight_traffic_light_intersection_traversal", C.INTERSECTION),
    ("on_intersection", C.INTERSECTION),
    ("traversing_intersection", C.INTERSECTION),
    ("traversing_roundabout", C.ROUNDABOUT),
    ("on_pickup_dropoff", C.ROUNDABOUT),
    ("traversing_pickup_dropoff", C.ROUNDABOUT),
    ("following_lane_with_lead", C.NORMAL_DRIVING),
    ("behind_long_vehicle", C.NORMAL_DRIVING),
    ("stationary", C.NORMAL_DRIVING),
    ("stopping_with_lead", C.NORMAL_DRIVING),
    ("something_new", C.NORMAL_DRIVING),
], ids=lambda v: v if isinstance(v, str) else None)
def test_default_mapping(name, cls):
    assert ScenarioMap().classify(name) is cls


def _tags(*rows):
    return ScenarioTags(
        np.array([r[0] for r in rows]), np.array([r[1] for r in rows], np.int64), np.array([r[2] for r in rows], np.int64),
        tuple(tuple(r[3]) for r in rows),
    )


def test_priority_agent_tags_and_scene_tags():
    tags = _tags(
        ("following_lane_without_lead", 0, 100, []),  # whole scene
        ("starting_left_turn", 10, 30, ["a"]),
        ("changing_lane_to_right", 20, 40, ["a"]),
        ("traversing_roundabout", 20, 40, ["b"]),
    )
    agent = np.array(["a", "a", "a", "b", "b", "c", "c"])
    t0 = np.array([5, 15, 25, 25, 50, 25, 200], np.int64)
    cls, tagged = classes_from_tags(tags, ScenarioMap(), agent, t0)
    assert cls.tolist() == [C.NORMAL_DRIVING, C.INTERSECTION, C.LANE_CHANGE, C.ROUNDABOUT, C.NORMAL_DRIVING, C.NORMAL_DRIVING, C.NORMAL_DRIVING]
    assert tagged.tolist() == [True, True, True, True, True, True, False]


@pytest.mark.parametrize("seed", [4, 11, 12])
def test_agent_tags_match_exactly_the_named_agents_of_a_batch(seed: int):
    """Random tags naming agents in and out of the batch (ids sorting before, between and after the batch's)
    against a per-instance reference: the highest-priority active tag wins, scene tags apply to all."""
    from replay.scenarios import PRIORITY

    rng = np.random.default_rng(seed)
    pool = ["a1", "a10", "a2", "b", "c7", "zz", "0x", "m"]
    names = ["starting_left_turn", "changing_lane_to_left", "traversing_roundabout", "following_lane_with_lead"]
    rows = []
    for _ in range(60):
        start = int(rng.integers(0, 100))
        who = [] if rng.random() < 0.2 else list(rng.choice(pool, int(rng.integers(1, 4)), replace=False))
        rows.append((str(rng.choice(names)), start, start + int(rng.integers(0, 30)), who))
    tags = _tags(*rows)
    agent = rng.choice(["a1", "a2", "b", "m", "q"], 300)
    t0 = rng.integers(-5, 140, 300).astype(np.int64)
    cls, tagged = classes_from_tags(tags, ScenarioMap(), agent, t0)
    for i in range(300):
        active = [g for g, r in enumerate(rows) if r[1] <= t0[i] <= r[2] and (not r[3] or agent[i] in r[3])]
        assert tagged[i] == bool(active)
        if active:
            prio = [PRIORITY[ScenarioMap().classify(rows[g][0])] for g in active]
            assert cls[i] == ScenarioMap().classify(rows[active[int(np.argmax(prio))]][0])
        else:
            assert cls[i] == C.NORMAL_DRIVING
    assert tagged.sum() > 100 and (~tagged).sum() > 10
    empty = classes_from_tags(tags, ScenarioMap(), np.array([], str), np.array([], np.int64))
    assert empty[0].shape == (0,) and empty[1].shape == (0,)


def test_override_file_comes_first(tmp_path):
    path = tmp_path / "map.json"
    path.write_text('{"patterns": [["following_lane_*", "lane_change"]]}')
    smap = ScenarioMap.load(path)
    assert smap.classify("following_lane_with_lead") is C.LANE_CHANGE
    assert smap.classify("starting_left_turn") is C.INTERSECTION  # defaults still apply
    toml = tmp_path / "map.toml"
    toml.write_text('patterns = [["stationary", "intersection"]]\n')
    assert ScenarioMap.load(toml).classify("stationary") is C.INTERSECTION


@pytest.mark.parametrize("text", ['{"patterns": [["x", "highway"]]}', '{"nope": 1}', "not json"], ids=["bad_class", "no_patterns", "not_json"])
def test_bad_override_file_is_a_clear_error(tmp_path, text):
    path = tmp_path / "map.json"
    path.write_text(text)
    with pytest.raises(ConfigError, match="--scenario-map"):
        ScenarioMap.load(path)
