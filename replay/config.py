"""Run configuration: frozen dataclasses with Enums, built once at the edge (CLI or TOML).

The core never sees a ``dict[str, Any]``.
"""

from __future__ import annotations

import enum
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any


class Role(enum.Enum):
    """What uqreplay does with a channel."""

    MAP = "map"
    TRACKS = "tracks"  # native: the ego is one of the tracked agents (TrackedObjects.ego_id)
    EGO = "ego"  # a channel holding only the ego's state (ROS 2 nav_msgs/Odometry); read into the tracks
    PREDICTIONS = "predictions"
    SCENARIO = "scenario"
    IGNORED = "ignored"


class TimeSource(enum.Enum):
    """Which clock aligns predictions with tracks."""

    STAMP = "stamp"  # the message's own stamp (default)
    LOG = "log"  # MCAP log_time


class Reference(enum.Enum):
    """The reference route of the Frenet frame."""

    MAP = "map"  # lane route from the map, chosen by the most probable mode (default)
    MODE = "mode"  # the most probable mode's own path (used when there is no map)
    OBSERVED = "observed"  # the observed future path: an analysis option, not a valid prediction set


@dataclass(frozen=True)
class TopicMap:
    """Topic overrides from ``--topic ROLE=NAME`` (repeatable); roles not named are found by schema."""

    overrides: tuple[tuple[Role, str], ...] = ()

    @classmethod
    def parse(cls, items: tuple[str, ...] | list[str]) -> TopicMap:
        """Parse ``ROLE=NAME`` strings.

        Raises:
            ValueError: naming the item and the valid roles.
        """
        out = []
        for item in items:
            role, sep, topic = item.partition("=")
            try:
                r = Role(role.strip())
            except ValueError:
                r = None
            if not sep or not topic or r is None or r is Role.IGNORED:
                valid = ", ".join(x.value for x in Role if x is not Role.IGNORED)
                raise ValueError(f"--topic {item!r}: expected ROLE=NAME with ROLE one of {valid}")
            out.append((r, topic.strip()))
        return cls(tuple(out))

    def topics_for(self, role: Role) -> tuple[str, ...]:
        """Topics explicitly given for ``role`` (empty: found by schema)."""
        return tuple(t for r, t in self.overrides if r is role)

    def role_of(self, topic: str) -> Role | None:
        """The role explicitly given to ``topic``, if any."""
        for r, t in self.overrides:
            if t == topic:
                return r
        return None


@dataclass(frozen=True)
class ReadConfig:
    """How the log is read and aligned."""

    topics: TopicMap = field(default_factory=TopicMap)
    time_source: TimeSource = TimeSource.STAMP
    batch_messages: int = 128  # prediction messages per streamed batch: bounds memory (128: ~10 % faster than 64 for ~30 MB)
    max_gap_s: float = 0.3  # largest gap between two observations that interpolation may bridge
    reference: Reference = Reference.MAP
    scenario_map: Path | None = None  # JSON or TOML overriding the tag-name → class table
    map_file: Path | None = None  # lanelet2 .osm map (used when the log has none or it fails to load)
    workers: int = 0  # processes of the streaming pass (0: the machine's cores, at most 4; 1: this process only)


def to_jsonable(obj: Any) -> Any:
    """A dataclass config as plain JSON values (Enums by value, Paths as strings)."""

    def conv(v: Any) -> Any:
        if isinstance(v, enum.Enum):
            return v.value
        if isinstance(v, Path):
            return str(v)
        if isinstance(v, dict):
            return {str(conv(k)): conv(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [conv(x) for x in v]
        return v

    return conv(asdict(obj))
