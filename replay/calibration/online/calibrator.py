"""The online calibrator of one predictor: per scenario class (and the pooled ``all``) a score basis refreshed
on a fixed clock from matured outcomes only, and per alpha the rule's level in force at every prediction.

**Refresh rule.** Epoch boundaries are ``b_0 = start + warmup_s`` (``start`` the predictor's first t0; ``b_0 =
start`` with a saved calibration, whose knot basis serves from the first prediction) and ``b_j = b_0 + j
refresh_s``. At each ``b_j`` a class's basis is refitted (:class:`~replay.calibration.online.basis.CopulaBasis`)
on its last ``basis_instances`` instances whose outcome arrived at or before ``b_j``, split by agent into the
per-step CDFs' half and the joint score's half, when there are ``min_basis_instances`` of them; otherwise the
class keeps its basis (the saved one, an earlier one, or none: predictions made without a basis are not scored
online and are counted as ``n_unscored``). A prediction made in ``[b_j, b_{j+1})`` is scored under the basis of
``b_j``: nothing that arrives after its t0 enters it.

The rules (``replay.calibration.online.rules``) then run over the class's scored predictions with delayed
feedback (``replay.calibration.online.schedule``). Their state crosses refreshes unchanged: a level keeps its
meaning (the calibration's region at ``alpha = 1 - level``) whatever basis maps it to radii.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from replay.calibration.fileformat import CalibrationSet
from replay.calibration.online._kernels import run_rule
from replay.calibration.online.basis import Basis, CopulaBasis, KnotBasis, basis_half
from replay.calibration.online.config import OnlineConfig
from replay.calibration.online.schedule import event_order, max_pending
from replay.errors import CalibrationError
from replay.model import POOLED_LABEL, SCENARIO_LABELS
from replay.typing import NDArrayBool, NDArrayFloat, NDArrayInt

LABELS = (*SCENARIO_LABELS, POOLED_LABEL)


@dataclass(frozen=True, eq=False)
class ClassTrack:
    """The online calibration of one class: its scored predictions in creation order and, per alpha, the level
    in force at each and whether it was covered there.

    Attributes:
        label: the class (or ``all``).
        alphas: the miscoverage targets, the first axis of ``level`` and ``covered``.
        rows: (n,) the scored instances, as indices into the predictor's instances, by t0 (stable).
        t0_ns, arrival_ns: (n,) when each was made and when its outcome arrived.
        epoch: (n,) the basis each was scored under, an index into ``bases``.
        bases: the bases, one per epoch that scored something.
        level: (A, n) the level recorded at creation.
        covered: (A, n) whether the observed future was in the region at that level.
        max_pending: the most predictions waiting for their outcome at once (P in the long-run bounds).
        n_unscored: the class's predictions made before it had a basis.
        probes: (m,) the probes of this class (indices into ``calibrate_online``'s ``probe_t0_ns``) made once it
            had a basis: times at which the region in force is asked for without an outcome to score (the
            incomplete predictions the outputs draw); probe_epoch (m,) and probe_level (A, m) as for ``rows``.
    """

    label: str
    alphas: tuple[float, ...]
    rows: NDArrayInt
    t0_ns: NDArrayInt
    arrival_ns: NDArrayInt
    epoch: NDArrayInt
    bases: tuple[Basis, ...]
    level: NDArrayFloat
    covered: NDArrayBool
    max_pending: int
    n_unscored: int
    probes: NDArrayInt = field(default_factory=lambda: np.zeros(0, np.int64))
    probe_epoch: NDArrayInt = field(default_factory=lambda: np.zeros(0, np.int64))
    probe_level: NDArrayFloat = field(default_factory=lambda: np.zeros((0, 0)))

    @property
    def n(self) -> int:
        """Scored predictions."""
        return int(self.rows.size)

    def radii(self, alpha_index: int, positions: NDArrayInt | None = None) -> NDArrayFloat:
        """(m, T, 2) radii in force for the scored predictions at ``positions`` (None: all), at one alpha."""
        pos = np.arange(self.n) if positions is None else np.asarray(positions, np.int64)
        if not self.bases:
            return np.zeros((0, 0, 2))
        n_steps = _n_steps(self.bases[0])
        out = np.empty((pos.size, n_steps, 2))
        ep = self.epoch[pos]
        for e in np.unique(ep).tolist():
            at = np.flatnonzero(ep == e)
            out[at] = self.bases[e].radii(self.level[alpha_index, pos[at]])
        return out

    def probe_radii(self, alpha_index: int, positions: NDArrayInt) -> NDArrayFloat:
        """(m, T, 2) radii in force at the probes at ``positions`` (indices into ``probes``), at one alpha."""
        pos = np.asarray(positions, np.int64)
        out = np.empty((pos.size, _n_steps(self.bases[0]) if self.bases else 0, 2))
        ep = self.probe_epoch[pos]
        for e in np.unique(ep).tolist():
            at = np.flatnonzero(ep == e)
            out[at] = self.bases[e].radii(self.probe_level[alpha_index, pos[at]])
        return out

    def basis_kind(self) -> NDArrayInt:
        """(n,) 1 where the prediction was scored under a saved calibration's knot basis, else 0."""
        kinds = np.array([isinstance(b, KnotBasis) for b in self.bases], dtype=np.int64)
        return kinds[self.epoch] if self.n else np.zeros(0, np.int64)


def _n_steps(basis: Basis) -> int:
    return int((basis.sorted_d1 if isinstance(basis, CopulaBasis) else basis.knot_radii).shape[1])


@dataclass(frozen=True, eq=False)
class OnlineCalibration:
    """The online calibration of one predictor: its config, alphas and one :class:`ClassTrack` per label."""

    config: OnlineConfig
    alphas: tuple[float, ...]
    n_instances: int
    tracks: Mapping[str, ClassTrack]
    epoch_starts_ns: NDArrayInt = field(default_factory=lambda: np.zeros(0, np.int64))

    n_probes: int = 0

    def positions(self, label: str) -> NDArrayInt:
        """(N,) each instance's position in ``tracks[label]``, -1 where the class did not score it."""
        pos = np.full(self.n_instances, -1, np.int64)
        tr = self.tracks[label]
        pos[tr.rows] = np.arange(tr.n)
        return pos

    def probe_positions(self, label: str) -> NDArrayInt:
        """(M,) each probe's position in ``tracks[label].probes``, -1 where the class had no basis at its time."""
        pos = np.full(self.n_probes, -1, np.int64)
        tr = self.tracks[label]
        pos[tr.probes] = np.arange(tr.probes.size)
        return pos


def _saved_basis(saved: CalibrationSet | None, label: str, alphas: tuple[float, ...]) -> KnotBasis | None:
    if saved is None:
        return None
    ivs = [saved.interval(label, a) for a in saved.alphas]
    return KnotBasis.from_radii(list(saved.alphas), [iv.q_s_m for iv in ivs], [iv.q_d_m for iv in ivs])


def calibrate_online(
    err_sd_m: np.ndarray,
    mode_mask: NDArrayBool,
    scenario: NDArrayInt,
    group: np.ndarray,
    t0_ns: NDArrayInt,
    arrival_ns: NDArrayInt,
    alphas: tuple[float, ...],
    cfg: OnlineConfig,
    saved: CalibrationSet | None = None,
    probe_t0_ns: NDArrayInt | None = None,
    probe_scenario: NDArrayInt | None = None,
) -> OnlineCalibration:
    """Run the online calibrator over one predictor's complete instances.

    Args:
        err_sd_m: (N, K, T, 2) signed Frenet errors (float32 or float64; rows may be read on demand).
        mode_mask: (N, K) True where the mode exists.
        scenario: (N,) class codes (``replay.model.ScenarioClass``).
        group: (N,) the agent of each instance (the halves of a basis are split by agent).
        t0_ns: (N,) prediction times.
        arrival_ns: (N,) when each outcome is complete (``schedule.arrival_times_ns``).
        alphas: miscoverage targets.
        cfg: the rule and the refresh rule.
        saved: a saved calibration to start from (its radii make each class's first basis).
        probe_t0_ns, probe_scenario: (M,) times and classes at which to record the level in force without
            scoring anything (the incomplete predictions, whose regions the outputs draw); they never arrive.

    Returns:
        The :class:`OnlineCalibration`.

    Raises:
        CalibrationError: inconsistent shapes, or an outcome that arrives before its prediction.
    """
    t0 = np.asarray(t0_ns, np.int64)
    arrival = np.asarray(arrival_ns, np.int64)
    n = t0.size
    if arrival.shape != (n,) or np.shape(scenario) != (n,) or np.shape(group) != (n,) or np.shape(mode_mask)[0] != n:
        raise CalibrationError(f"online calibrator: instance arrays of {n} rows do not agree in shape")
    if n and (arrival <= t0).any():
        raise CalibrationError("online calibrator: an outcome arrives at or before its prediction")
    alphas = tuple(float(a) for a in alphas)
    mask = np.asarray(mode_mask, bool)
    half = basis_half(group, cfg.seed) if n else np.zeros(0, bool)
    start = int(t0.min()) if n else 0
    b0 = start + (0 if saved is not None else int(round(cfg.warmup_s * 1e9)))
    step = int(round(cfg.refresh_s * 1e9))
    n_bounds = 1 + (max(0, int(t0.max()) - b0) // step if n else 0)
    bounds = b0 + step * np.arange(n_bounds, dtype=np.int64)
    codes = np.asarray(scenario, np.int64)
    p_t0 = np.zeros(0, np.int64) if probe_t0_ns is None else np.asarray(probe_t0_ns, np.int64)
    p_code = np.zeros(0, np.int64) if probe_scenario is None else np.asarray(probe_scenario, np.int64)
    tracks = {}
    for label in LABELS:
        sel = np.ones(n, bool) if label == POOLED_LABEL else codes == SCENARIO_LABELS.index(label)
        p_sel = np.ones(p_t0.size, bool) if label == POOLED_LABEL else p_code == SCENARIO_LABELS.index(label)
        tracks[label] = _track(label, np.flatnonzero(sel), err_sd_m, mask, half, t0, arrival, alphas, cfg, bounds,
                               _saved_basis(saved, label, alphas), p_t0, np.flatnonzero(p_sel))
    return OnlineCalibration(cfg, alphas, n, tracks, bounds, int(p_t0.size))


def _track(label, rows, err, mask, half, t0, arrival, alphas, cfg, bounds, first: KnotBasis | None,  # noqa: ANN001, PLR0913
           probe_t0, probes) -> ClassTrack:  # noqa: ANN001
    rows = rows[np.argsort(t0[rows], kind="stable")]
    probes = probes[np.argsort(probe_t0[probes], kind="stable")]
    t_probes = probe_t0[probes]
    probe_pos, probe_ep = [], []
    t_rows = t0[rows]
    by_arrival = rows[np.argsort(arrival[rows], kind="stable")]
    arr_sorted = arrival[by_arrival]
    bases: list[Basis] = []
    current: Basis | None = first
    current_index = -1
    last_window = (-1, -1)
    parts_pos, parts_epoch, parts_j, parts_s, parts_n2 = [], [], [], [], []
    for j, b in enumerate(bounds.tolist()):
        matured = int(np.searchsorted(arr_sorted, b, side="right"))
        window = (max(0, matured - cfg.basis_instances), matured)
        if matured - window[0] >= cfg.min_basis_instances and window != last_window:
            w = by_arrival[window[0]:window[1]]
            d1, d2 = np.sort(w[~half[w]]), np.sort(w[half[w]])
            if d1.size and d2.size:
                current, current_index, last_window = CopulaBasis.fit(err, mask, d1, d2), -1, window
        lo = int(np.searchsorted(t_rows, b, side="left"))
        hi = int(np.searchsorted(t_rows, bounds[j + 1], side="left")) if j + 1 < bounds.size else t_rows.size
        p_lo = int(np.searchsorted(t_probes, b, side="left"))
        p_hi = int(np.searchsorted(t_probes, bounds[j + 1], side="left")) if j + 1 < bounds.size else t_probes.size
        if current is None or (hi <= lo and p_hi <= p_lo):
            continue
        if current_index < 0:
            bases.append(current)
            current_index = len(bases) - 1
        probe_pos.append(np.arange(p_lo, p_hi))
        probe_ep.append(np.full(p_hi - p_lo, current_index, np.int64))
        jstar, score = current.critical_ranks(err, mask, rows[lo:hi])
        parts_pos.append(np.arange(lo, hi))
        parts_epoch.append(np.full(hi - lo, current_index, np.int64))
        parts_j.append(jstar)
        parts_s.append(score)
        parts_n2.append(np.full(hi - lo, current.n2, np.int64))
    pos = np.concatenate(parts_pos) if parts_pos else np.zeros(0, np.int64)
    scored = rows[pos]
    cat = lambda parts, dt: np.concatenate(parts) if parts else np.zeros(0, dt)  # noqa: E731
    jstar, score, n2 = cat(parts_j, np.int64), cat(parts_s, np.float64), cat(parts_n2, np.int64)
    pending = max_pending(event_order(t0[scored], arrival[scored])[0])
    # Probes are creations whose outcome never arrives: they record the level in force and change nothing.
    ppos = np.concatenate(probe_pos) if probe_pos else np.zeros(0, np.int64)
    m = ppos.size
    never = np.iinfo(np.int64).max - 1
    kind, index = event_order(np.concatenate([t0[scored], t_probes[ppos]]),
                              np.concatenate([arrival[scored], np.full(m, never, np.int64)]))
    level, cov = run_rule(cfg, kind, index, np.concatenate([jstar, np.ones(m, np.int64)]),
                          np.concatenate([n2, np.ones(m, np.int64)]), np.concatenate([score, np.full(m, np.nan)]), alphas)
    k = scored.size
    return ClassTrack(
        label=label, alphas=alphas, rows=scored, t0_ns=t0[scored], arrival_ns=arrival[scored],
        epoch=cat(parts_epoch, np.int64), bases=tuple(bases), level=level[:, :k], covered=cov[:, :k],
        max_pending=pending, n_unscored=int(rows.size - scored.size),
        probes=probes[ppos], probe_epoch=cat(probe_ep, np.int64), probe_level=level[:, k:],
    )
