"""The logistic function of the reliability models and the risk, scipy's ``expit``, imported on first use:
importing ``scipy.special`` takes about 0.3 s (more on a busy host), which the start of the main job, the streaming
pass and a run that stops at a bad option should not pay. (numpy's ``1 / (1 + exp(-x))`` is not a substitute: its
``exp`` differs from scipy's in the last bit for about 2 % of the values on this machine.)"""

from __future__ import annotations

from typing import Any


def expit(x: Any) -> Any:
    """``scipy.special.expit(x)``: ``1 / (1 + exp(-x))``, without overflow."""
    from scipy.special import expit as scipy_expit  # noqa: PLC0415 - deliberately lazy, see above

    return scipy_expit(x)
