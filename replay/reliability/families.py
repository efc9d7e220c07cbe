"""The reliability-model families: their names and parameters, their evaluation in original units, and the
family of each scenario class.

Model building blocks, in original units (x, y in metres)::

    P(x)  = a x³ + b x² + c x + d
    E(x)  = f·exp(g x + h)                       h is fixed at 0 (see below)
    SD(x) = k m e^{-m x} / (e^{-m x} + z)²       a logistic-derivative bump, m > 0, z > 0

``f·exp(g x + h)`` is degenerate in (f, h): only ``f·e^h`` is identifiable. h is fixed at 0 and reported as
0.0, so that the covariance of a fit is not singular by construction.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from types import MappingProxyType

import numpy as np
from replay.reliability.logistic import expit

from replay.errors import ConfigError
from replay.typing import NDArrayFloat


class Family(enum.Enum):
    """Reliability-model family ``y = RM(x)``.

    Attributes:
        P: cubic ``a x³ + b x² + c x + d``.
        PE: ``P + E``, with ``E(x) = f·exp(g x + h)`` (h fixed at 0).
        PSD: ``P + SD``, with ``SD(x) = k m e^{-mx} / (e^{-mx} + z)²``.
        PSDE_PSD: two segments in x, ``P + SD + E`` below the breakpoint and ``P + SD`` from it on. The
            breakpoint is chosen by least squares over the candidates with enough points on each side.
    """

    P = "P"
    PE = "PE"
    PSD = "PSD"
    PSDE_PSD = "PSDE_PSD"


#: Default family per scenario class, as in the paper. Read-only; pass another mapping to override.
DEFAULT_FAMILIES: Mapping[str, Family] = MappingProxyType(
    {
        "normal_driving": Family.PSD,
        "lane_change": Family.PSDE_PSD,
        "intersection": Family.PE,
        "roundabout": Family.PE,
        "all": Family.PSD,
    }
)


def family_for(scenario: str | enum.Enum, families: Mapping[str, Family] = DEFAULT_FAMILIES) -> Family:
    """Return the reliability-model family configured for a scenario class.

    Args:
        scenario: scenario class name (``"lane_change"``, ...) or an Enum whose value is that name.
        families: scenario name → family. Defaults to :data:`DEFAULT_FAMILIES`.

    Returns:
        The family for ``scenario``.

    Raises:
        ConfigError: the scenario has no family in ``families``.

    Examples:
        >>> family_for("lane_change")
        <Family.PSDE_PSD: 'PSDE_PSD'>
    """
    name = scenario.value if isinstance(scenario, enum.Enum) else scenario
    try:
        return families[name]
    except KeyError:
        known = ", ".join(sorted(families))
        raise ConfigError(
            f"reliability family: scenario {name!r} has no family; known scenarios: {known}. "
            "Add it to the scenario→family table."
        ) from None


_P_NAMES = ("a", "b", "c", "d")
_E_NAMES = ("f", "g", "h")
_SD_NAMES = ("k", "m", "z")
_PARAM_NAMES: Mapping[Family, tuple[str, ...]] = MappingProxyType(
    {
        Family.P: _P_NAMES,
        Family.PE: _P_NAMES + _E_NAMES,
        Family.PSD: _P_NAMES + _SD_NAMES,
        Family.PSDE_PSD: _P_NAMES + _SD_NAMES + _E_NAMES,
    }
)


def _eval_segment(x: NDArrayFloat, p: Mapping[str, float]) -> NDArrayFloat:
    """Evaluate ``P + SD + E`` in original units; absent terms are zero.

    SD is computed as ``(k m / z)·σ'(m x + ln z)``, which equals ``k m e^{-mx}/(e^{-mx}+z)²`` and never
    overflows.
    """
    y = ((p["a"] * x + p["b"]) * x + p["c"]) * x + p["d"]
    if p.get("k", 0.0) != 0.0:
        s = expit(p["m"] * x + math.log(p["z"]))
        y = y + (p["k"] * p["m"] / p["z"]) * s * (1.0 - s)
    if p.get("f", 0.0) != 0.0:
        with np.errstate(over="ignore"):
            y = y + p["f"] * np.exp(p["g"] * x + p.get("h", 0.0))
    return y
