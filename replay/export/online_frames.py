"""The online radii in the exporters' frames: under ``--calibrator online`` each stored instance that the online
calibrator scored gets the radii in force at its t0 for its class (``replay.pipeline.online``), instead of the
offline class radii.

An incomplete instance (its track ends before the horizon) is not scored, but the region in force at its t0 is
drawn, as for every other prediction of its class at that time. An instance made before its class had a basis
keeps the offline radii, and says so (``AnnotatedBatch.online`` is False): nothing is drawn as online that was not.
"""

from __future__ import annotations

import numpy as np

from replay.model import SCENARIO_LABELS
from replay.typing import NDArrayBool, NDArrayFloat, NDArrayInt


class OnlineRadii:
    """The online radii of one predictor at one alpha, looked up by instance (its index among the complete ones).

    Args:
        online: the predictor's ``OnlineEvaluation``.
        alpha: one of its alphas.
    """

    def __init__(self, online, alpha: float) -> None:  # noqa: ANN001 - a replay.pipeline.online.OnlineEvaluation
        cal = online.calibration
        self.label = online.config.label
        self.alpha_index = cal.alphas.index(float(alpha))
        self.tracks = [cal.tracks[lbl] for lbl in SCENARIO_LABELS]
        self.positions = np.stack([cal.positions(lbl) for lbl in SCENARIO_LABELS])  # (C, N)
        self.probe_positions = np.stack([cal.probe_positions(lbl) for lbl in SCENARIO_LABELS])  # (C, M)

    def lookup(self, instance: NDArrayInt, incomplete: NDArrayInt, scenario: NDArrayInt, n_steps: int
               ) -> tuple[NDArrayBool, NDArrayFloat, NDArrayFloat, NDArrayBool, NDArrayBool]:
        """For stored instances of classes ``scenario``, given by their index among the complete ones
        (``instance``, -1 for an incomplete one) or among the incomplete ones (``incomplete``, -1 for a complete one):

        Returns:
            (n,) whether online radii are drawn; (n, T) q_s and q_d in force (NaN where not); (n,) whether it was
            covered there; (n,) whether it was scored (complete and made once its class had a basis).
        """
        n = instance.size
        drawn = np.zeros(n, bool)
        scored = np.zeros(n, bool)
        q = np.full((n, n_steps, 2), np.nan)
        covered = np.zeros(n, bool)
        pos = np.full(n, -1, np.int64)
        ok = instance >= 0
        pos[ok] = self.positions[scenario[ok], instance[ok]]
        ppos = np.full(n, -1, np.int64)
        pk = incomplete >= 0
        if self.probe_positions.shape[1]:
            ppos[pk] = self.probe_positions[scenario[pk], incomplete[pk]]
        for c, tr in enumerate(self.tracks):
            at = np.flatnonzero((scenario == c) & (pos >= 0))
            if at.size:
                q[at] = tr.radii(self.alpha_index, pos[at])
                covered[at] = tr.covered[self.alpha_index, pos[at]]
                scored[at] = drawn[at] = True
            at = np.flatnonzero((scenario == c) & (ppos >= 0))
            if at.size:
                q[at] = tr.probe_radii(self.alpha_index, ppos[at])
                drawn[at] = True
        return drawn, q[..., 0], q[..., 1], covered, scored
