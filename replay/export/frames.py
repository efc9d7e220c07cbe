"""Per-instance annotations shared by the exporters, streamed from the aligned tables.

For every stored instance (one agent's prediction at one t0) at the display alpha: its scenario's
calibrated half-widths, the critical step, the interval band outline around each mode in xy, the critical
point of each mode, and (for held-out complete instances) whether the truth was covered.

An instance of a class without a band (``insufficient_data`` without ``--fallback pooled``) is
*uncalibrated*: it has no critical step (-1), no critical point (NaN) and is never counted as covered; the
viewers draw it without a band, in their "uncalibrated" style, with the reason
(:attr:`replay.export.cells.Cell.reason`).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from replay import metrics
from replay.export.online_frames import OnlineRadii
from replay.pipeline.evaluate import Evaluation
from replay.io.store.aligned import iter_rows, read_meta
from replay.model import SCENARIO_LABELS, Completeness
from replay.typing import NDArrayBool, NDArrayFloat, NDArrayInt


_BAND_BLOCK = 256  # instances per block in band_outline_xy (temporaries of a few MB)


def display_alpha(alphas: tuple[float, ...]) -> float:
    """The alpha drawn in the viewers: 0.1 when calibrated, else the middle one."""
    return 0.1 if 0.1 in alphas else sorted(alphas)[len(alphas) // 2]


def band_outline_xy(pred_xy_m: NDArrayFloat, q_s_m: NDArrayFloat, q_d_m: NDArrayFloat) -> NDArrayFloat:
    """Outline of the interval band around each mode, in the map frame.

    The Frenet box at step t is ``[s_t ± q_s,t] × [d_t ± q_d,t]``; drawn around the mode with the mode's own
    tangent standing in for the route's. The outline runs along the left edge forward, round the front cap
    (extended by q_s at the last step), back along the right edge, and closes at the rear cap.

    Args:
        pred_xy_m: (N, K, T, 2) modes.
        q_s_m: (N, T) longitudinal half-widths per instance.
        q_d_m: (N, T) lateral half-widths per instance.

    Returns:
        (N, K, 2T + 3, 2) closed polylines (first point repeated last); NaN for masked modes.
    """
    p = pred_xy_m
    if p.shape[0] > _BAND_BLOCK:  # per-instance arithmetic: blocks bound the temporaries, same values
        first = band_outline_xy(p[:_BAND_BLOCK], q_s_m[:_BAND_BLOCK], q_d_m[:_BAND_BLOCK])
        out = np.empty((p.shape[0], *first.shape[1:]), dtype=first.dtype)
        out[:_BAND_BLOCK] = first
        for start in range(_BAND_BLOCK, p.shape[0], _BAND_BLOCK):
            sl = slice(start, start + _BAND_BLOCK)
            out[sl] = band_outline_xy(p[sl], q_s_m[sl], q_d_m[sl])
        return out
    tangent = np.gradient(p, axis=2) if p.shape[2] > 1 else np.zeros_like(p)
    norm = np.linalg.norm(tangent, axis=-1, keepdims=True)
    tangent = np.where(norm > 1e-9, tangent / np.where(norm > 1e-9, norm, 1.0), np.array([1.0, 0.0]))
    normal = np.stack([-tangent[..., 1], tangent[..., 0]], axis=-1)  # left of the direction of travel
    qs = np.minimum(q_s_m, 1e6)[:, None, :, None]
    qd = np.minimum(q_d_m, 1e6)[:, None, :, None]
    left = p + normal * qd
    right = p - normal * qd
    front = p[:, :, -1:] + tangent[:, :, -1:] * qs[:, :, -1:]
    back = p[:, :, :1] - tangent[:, :, :1] * qs[:, :, :1]
    return np.concatenate([back, left, front, right[:, :, ::-1], back], axis=2)


@dataclass(frozen=True)
class AnnotatedBatch:
    """A batch of stored instances of one predictor with their annotations at one alpha.

    Attributes:
        predictor: predictor key.
        alpha: the alpha the annotations are for.
        step_s: prediction step.
        t0_ns, log_time_ns: (n,) prediction time and the log time of the carrying message.
        agent_id: (n,) str.
        scenario: (n,) int ScenarioClass codes.
        completeness: (n,) Completeness codes.
        pred_xy_m: (n, K, T, 2); mode_mask, mode_prob: (n, K); gt_xy_m: (n, T, 2).
        q_s_m, q_d_m: (n, T) the scenario's calibrated half-widths (inf when insufficient without fallback).
        fallback: (n,) True where the pooled calibration stands in for the scenario's (no guarantee).
        uncalibrated: (n,) True where no band is drawn: the class's radii are not finite (insufficient data
            and no fallback). Such an instance has no critical step and is never counted as covered.
        critical_step: (n,) reliable steps (0 = not even step 1), from the fitted reliability model; -1 where
            there is no critical point (an uncalibrated instance, or a class without calibration instances).
        critical_time_s: (n,) critical_step * step_s; NaN where critical_step is -1.
        band_xy_m: (n, K, 2T + 3, 2) band outlines (meaningless where uncalibrated: not drawn).
        critical_xy_m: (n, K, 2) each mode's position at its last reliable step (at step 1 when 0); NaN where
            critical_step is -1.
        is_test: (n,) held-out complete instance (metrics are measured on these).
        covered: (n,) joint coverage of the truth (False where not a test instance or uncalibrated).
        online: (n,) True where the radii are the online calibrator's in force at t0 (``--calibrator online``;
            then exactly these are judged, ``is_test``); False: the offline calibration's.
    """

    predictor: str
    alpha: float
    step_s: float
    t0_ns: NDArrayInt
    log_time_ns: NDArrayInt
    agent_id: np.ndarray
    scenario: NDArrayInt
    completeness: NDArrayInt
    pred_xy_m: NDArrayFloat
    mode_mask: NDArrayBool
    mode_prob: NDArrayFloat
    gt_xy_m: NDArrayFloat
    q_s_m: NDArrayFloat
    q_d_m: NDArrayFloat
    fallback: NDArrayBool
    uncalibrated: NDArrayBool
    critical_step: NDArrayInt
    critical_time_s: NDArrayFloat
    band_xy_m: NDArrayFloat
    critical_xy_m: NDArrayFloat
    is_test: NDArrayBool
    covered: NDArrayBool
    online: NDArrayBool

    @property
    def n(self) -> int:
        """Number of instances."""
        return int(self.t0_ns.shape[0])


_COLUMNS = ("t0_ns", "log_time_ns", "agent_id", "scenario", "completeness", "pred_xy_m", "mode_mask", "mode_prob", "gt_xy_m", "err_sd_m")


def iter_annotated(
    store, evaluation: Evaluation, alpha: float, batch_size: int = 2048, *, outlines: bool = True, observed: bool = True,
) -> Iterator[AnnotatedBatch]:
    """Stream the stored instances of one predictor with their annotations at ``alpha``, in store order.

    ``outlines`` False leaves ``band_xy_m`` empty ((n, K, 0, 2): a writer that draws the bands of some modes only
    computes them itself); ``observed`` False reads neither the observed future nor the errors (``gt_xy_m`` NaN,
    ``covered`` False), for a writer that shows neither.
    """
    meta = read_meta(store)
    cal = evaluation.calibration
    labels = SCENARIO_LABELS
    q_s = np.stack([cal.interval(lbl, alpha).q_s_m for lbl in labels])  # (C, T)
    q_d = np.stack([cal.interval(lbl, alpha).q_d_m for lbl in labels])
    fb = np.array([cal.interval(lbl, alpha).fallback for lbl in labels])
    unc = np.array([not cal.interval(lbl, alpha).is_finite for lbl in labels])
    crit = np.array([
        -1 if step is None else step
        for step in (evaluation.reliability[(lbl, alpha)].critical_step() for lbl in labels)
    ], dtype=np.int64)
    test_idx = evaluation.split.test_idx
    online = OnlineRadii(evaluation.online, alpha) if evaluation.online is not None else None
    complete_seen = rows_seen = 0
    columns = _COLUMNS if observed else tuple(c for c in _COLUMNS if c not in ("gt_xy_m", "err_sd_m"))
    for rows in iter_rows(store, columns, batch_size=batch_size):  # a record batch at a time: memory of a batch
        sc = rows["scenario"].astype(np.int64)
        n = sc.shape[0]
        complete = rows["completeness"] == Completeness.COMPLETE
        # Position of each complete row among the complete rows: its index in the evaluation's split.
        order = complete_seen + np.cumsum(complete) - 1
        inc_order = (rows_seen - complete_seen) + np.cumsum(~complete) - 1  # index among the incomplete rows
        complete_seen += int(complete.sum())
        rows_seen += n
        is_test = complete & np.isin(order, test_idx)
        pred = rows["pred_xy_m"].astype(np.float64)
        mask = rows["mode_mask"].astype(bool)
        qs, qd = q_s[sc], q_d[sc]
        covered = np.zeros(n, dtype=bool)
        e = None
        if observed and is_test.any():
            e = rows["err_sd_m"][is_test]  # float32: joint_covered compares it with the radii exactly
            # Instances share their scenario's radii: evaluate coverage one scenario at a time.
            sub = np.zeros(int(is_test.sum()), dtype=bool)
            for c in np.unique(sc[is_test]):
                if unc[c]:  # no band: nothing is covered, nothing is measured
                    continue
                sel = sc[is_test] == c
                sub[sel] = metrics.joint_covered(e[sel], mask[is_test][sel], q_s[c], q_d[c])
            covered[is_test] = sub
        fallback, uncal, scored = fb[sc], unc[sc], np.zeros(n, bool)
        if online is not None:  # the radii in force at t0 where the online calibrator scored the instance
            scored, os_, od_, ocov, judged = online.lookup(np.where(complete, order, -1), np.where(complete, -1, inc_order),
                                                           sc, meta.num_steps)
            qs, qd = np.where(scored[:, None], os_, qs), np.where(scored[:, None], od_, qd)
            finite = np.isfinite(qs).all(axis=1) & np.isfinite(qd).all(axis=1)
            uncal = np.where(scored, ~finite, uncal)
            fallback = fallback & ~scored
            covered = np.where(judged, ocov, False)
            is_test = judged  # the online calibrator judges every complete instance it scored, and only those
        steps = np.where(scored & uncal, -1, crit[sc])  # no critical point where the online region is the plane
        at = np.clip(steps, 1, meta.num_steps) - 1
        critical_xy = pred[np.arange(n)[:, None], np.arange(pred.shape[1])[None, :], at[:, None]]
        critical_xy[steps < 0] = np.nan
        batch = AnnotatedBatch(
            predictor=meta.predictor,
            alpha=alpha,
            step_s=meta.step_s,
            t0_ns=rows["t0_ns"].astype(np.int64),
            log_time_ns=rows["log_time_ns"].astype(np.int64),
            agent_id=rows["agent_id"],
            scenario=sc,
            completeness=rows["completeness"].astype(np.int64),
            pred_xy_m=pred,
            mode_mask=mask,
            mode_prob=rows["mode_prob"].astype(np.float64),
            gt_xy_m=rows["gt_xy_m"].astype(np.float64) if observed else np.full((n, meta.num_steps, 2), np.nan),
            q_s_m=qs,
            q_d_m=qd,
            fallback=fallback,
            uncalibrated=uncal,
            critical_step=steps,
            critical_time_s=np.where(steps >= 0, np.round(steps * meta.step_s, 6), np.nan),
            band_xy_m=band_outline_xy(pred, qs, qd) if outlines else np.zeros((n, pred.shape[1], 0, 2)),
            critical_xy_m=critical_xy,
            is_test=is_test,
            covered=covered,
            online=scored,
        )
        del rows, pred, e  # the read batch is not held while the consumer works on the annotated one
        yield batch
