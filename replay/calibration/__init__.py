"""Conformal calibration of per-step (s, d) interval half-widths, per scenario.

Three methods share one interface (``calibrate`` / ``calibrate_scenarios``):

- ``Method.COPULA``: the multimodal CopulaCPTS of DESIGN.md "Calibration". D1 gives, per step t and direction
  c, the empirical CDF ``G_tc`` of the best mode's |err| in counts 0..n1, interpolated linearly between
  consecutive D1 values (``ranks.interp_cdf``) and continued above the cell's largest D1 value by an exponential
  tail fitted to its top values (``ranks.tail_fit``): continuous and strictly increasing, where DESIGN.md's is a
  step function (``docs/method.md`` says why). On D2 the joint score of instance i is
  ``r_i = min_k max_{t,c} G_tc(e_iktc)``, one scalar consistent with the joint-coverage event "one mode inside
  every box"; a unit contributes one score (``units``). With ``s*`` the rank-k smallest unit score
  (``ceil((1 - alpha)(n + 1))``, or the PAC rank), the radius is ``q_tc = max{x : G_tc(x) <= s*}``, G's inverse
  (``ranks.copula_radii``). Then ``r <= s*`` exactly when ``e_tc <= q_tc`` for one mode at every (t, c), so
  coverage ``>= 1 - alpha`` holds in finite samples when the units are exchangeable (``docs/method.md``),
  whatever the interpolation or the tail model. DESIGN.md's hand example gives radii (4.5, 45) at alpha 0.6
  here, (5, 50) with its step CDF.
- ``Method.BONFERRONI``: per (t, c) split-conformal quantile of the best mode's |err| at level
  ``alpha / (2T)``, on D1 and D2 pooled (the union bound needs no second split). Valid, but wide.
- ``Method.PAPER``: the source paper's scheme: per (t, c) the minimum over modes of |err|, quantile at
  ``alpha / 2`` (Bonferroni across s and d only), on D1 and D2 pooled. It is *not* valid for joint coverage
  (the closest mode may change along the horizon) and is kept to reproduce the paper's under-coverage.

Modules:
    ``intervals``: ``Interval`` (one (scenario, alpha) result), ``Method``, ``CalibrationStatus``.
    ``scores``: per-instance scores (best mode, minimum over modes) and the checks of the error arrays.
    ``ranks``: exact conformal ranks (marginal and PAC), empirical-CDF counts, the interpolated CDF and the tail fit,
        the copula joint scores and radii.
    ``units``: one score per independent unit (a random instance's, or the largest), coverage per unit.
    ``methods``: ``calibrate`` and ``calibrate_scenarios``.
    ``fileformat``: ``CalibrationSet``, ``CalibrationFile``, their JSON form (files: ``replay.io.calibration_file``).
    ``splits``: seeded group splits into D1 / D2 / test.

Data conventions (all functions):
    err_sd_m: (N, K, T, 2) signed errors pred - gt in Frenet metres, last axis (s, d). Absent modes
        are NaN. float64, or float32 as stored in the aligned tables: float32 stays float32 and is upcast
        (exactly) to float64 block by block wherever arithmetic happens, so results equal the float64 path's.
    mode_mask: (N, K) bool, True where the mode exists; at least one mode per instance. Present modes must
        have finite errors at all T steps.
"""

from __future__ import annotations

from replay.calibration.fileformat import (
    FORMAT_VERSION,
    SCHEMA_NAME,
    CalibrationFile,
    CalibrationSet,
    InstanceKey,
    SplitKeys,
)
from replay.calibration.intervals import POOLED_SCENARIO, CalibrationStatus, Coverage, Guarantee, Interval, Method
from replay.calibration.methods import calibrate, calibrate_scenarios
from replay.calibration.ranks import conformal_rank, copula_joint_scores, n_needed_for_rank, n_needed_pac, pac_rank
from replay.calibration.scores import best_mode_abs_err, best_mode_index

__all__ = [
    "FORMAT_VERSION",
    "POOLED_SCENARIO",
    "SCHEMA_NAME",
    "CalibrationFile",
    "CalibrationSet",
    "CalibrationStatus",
    "Coverage",
    "Guarantee",
    "InstanceKey",
    "Interval",
    "Method",
    "SplitKeys",
    "best_mode_abs_err",
    "best_mode_index",
    "calibrate",
    "calibrate_scenarios",
    "conformal_rank",
    "copula_joint_scores",
    "n_needed_for_rank",
    "n_needed_pac",
    "pac_rank",
]
