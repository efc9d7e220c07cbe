"""The update rules, as the papers state them, in plain Python: the reference the compiled kernels
(``replay.calibration.online._kernels``) are held to, event for event.

Each rule moves a level ``l`` (``replay.calibration.online.basis``: at level l an instance is covered iff
``covered_at(l, ...)``; below 0 nothing is, at 1 and above everything is) and sees the events of one class in
the order of ``replay.calibration.online.schedule.event_order``: at a creation it records the level in force,
at an arrival it learns ``err`` (1 when that instance was not covered at the level recorded for it).

* **ACI** (Gibbs & Candes 2021): ``alpha_{t+1} = alpha_t + gamma (alpha - err_t)`` and ``l_t = 1 - alpha_t``:
  the region is the calibration's at ``alpha_t`` (empty for ``alpha_t >= 1``, everything for ``<= 0``).
* **AgACI** (Zaffran et al. 2022): one ACI expert per ``gamma_k``; the level is the Bernstein Online Aggregation
  (Wintenberger 2017, with the gradient trick, as ``opera::BOA`` computes it) of the experts' levels clipped to
  [0, 1], under the pinball loss at ``tau = 1 - alpha`` of the instance's score against the aggregate.
* **PID** (Angelopoulos, Candes & Tibshirani 2023): the quantile tracker on the [0, 1] score, ``q_{t+1} =
  q_t + eta (err_t - alpha)`` from ``q_1 = 1 - alpha``, plus the saturating integrator
  ``r_t(S_t) = K_I tan(S_t log(t + 1) / (C_sat (t + 1)))`` of the running miscoverage ``S_t = sum (err_i -
  alpha)`` over the t outcomes arrived (``+-inf`` past ``+-pi/2``). No scorecaster.

Arrays (every function): ``kind``, ``index`` the events; per instance ``jstar`` (int64), ``n2`` (int64, 0 for
a knot basis) and ``score`` (float64) as ``basis.critical_ranks`` gives them; ``alphas`` (A,). Returns the level
recorded for each instance, (A, n) float64, and whether it was covered there, (A, n) bool.
"""

from __future__ import annotations

import math

import numpy as np

from replay.calibration.online.basis import covered_at
from replay.calibration.online.schedule import CREATION
from replay.typing import NDArrayBool, NDArrayFloat, NDArrayInt

BOA_ETA_MAX = math.exp(350)  # opera's "not yet observed" learning rate
BOA_ETA_OBSERVED = math.exp(300)  # below it, every expert has seen a loss: the second-order term applies


def aci(kind: np.ndarray, index: NDArrayInt, jstar: NDArrayInt, n2: NDArrayInt, score: NDArrayFloat,
        alphas: NDArrayFloat, gamma: float) -> tuple[NDArrayFloat, NDArrayBool]:
    """ACI with learning rate ``gamma``, ``alpha_1 = alpha``."""
    n = jstar.size
    level, cov = np.zeros((len(alphas), n)), np.zeros((len(alphas), n), bool)
    for a, alpha in enumerate(alphas):
        alpha_t = float(alpha)
        for k, i in zip(kind.tolist(), index.tolist()):
            if k == CREATION:
                level[a, i] = 1.0 - alpha_t
                cov[a, i] = covered_at(level[a, i], jstar[i], n2[i], score[i])
            else:
                alpha_t += gamma * (alpha - (0.0 if cov[a, i] else 1.0))
    return level, cov


def _saturation(x: float, t: int, ki: float, csat: float) -> float:
    """The integrator ``K_I tan(x log(t + 1) / (C_sat (t + 1)))``, +-inf beyond +-pi/2 (the paper's ``r_t``)."""
    arg = x * math.log(t + 1) / (csat * (t + 1))
    if arg >= math.pi / 2:
        return math.inf
    if arg <= -math.pi / 2:
        return -math.inf
    return ki * math.tan(arg)


def pid(kind: np.ndarray, index: NDArrayInt, jstar: NDArrayInt, n2: NDArrayInt, score: NDArrayFloat,
        alphas: NDArrayFloat, eta: float, ki: float, csat: float) -> tuple[NDArrayFloat, NDArrayBool]:
    """The quantile tracker (step ``eta``) plus the integrator (``ki``, ``csat``; ``ki = 0`` turns it off)."""
    n = jstar.size
    level, cov = np.zeros((len(alphas), n)), np.zeros((len(alphas), n), bool)
    for a, alpha in enumerate(alphas):
        q_p = 1.0 - float(alpha)  # the P term's state, the quantile tracker
        s = 0.0  # running miscoverage over the arrived outcomes
        arrived = 0
        for k, i in zip(kind.tolist(), index.tolist()):
            if k == CREATION:
                integ = _saturation(s, arrived, ki, csat) if ki > 0 else 0.0
                level[a, i] = q_p + integ
                cov[a, i] = covered_at(level[a, i], jstar[i], n2[i], score[i])
            else:
                g = (0.0 if cov[a, i] else 1.0) - alpha
                q_p += eta * g
                s += g
                arrived += 1
    return level, cov


class _BOA:
    """Bernstein Online Aggregation with multiple learning rates and the gradient trick (``opera::BOA``)."""

    def __init__(self, n_experts: int) -> None:
        self.r_reg = np.zeros(n_experts)
        self.b = np.zeros(n_experts)
        self.v = np.zeros(n_experts)
        self.eta = np.full(n_experts, BOA_ETA_MAX)

    def aggregate(self, experts: NDArrayFloat) -> float:
        """The weighted mean of the experts' values, weights ``exp(eta R_reg)`` normalised (summed in order)."""
        lw = self.eta * self.r_reg
        w = np.exp(lw - lw.max())
        total, acc = 0.0, 0.0
        for k in range(w.size):
            total += w[k]
        for k in range(w.size):
            acc += (w[k] / total) * experts[k]
        return acc

    def update(self, experts: NDArrayFloat, pred: float, grad: float) -> None:
        """One loss: the linearized pinball loss ``grad * x`` of each expert's ``x`` against the aggregate's."""
        r = grad * pred - grad * experts  # instantaneous regret of the aggregate against each expert
        self.b = np.maximum(self.b, np.abs(r))
        self.v = self.v + r * r
        with np.errstate(divide="ignore"):
            self.eta = np.minimum(np.minimum(1.0 / (2.0 * self.b), np.sqrt(math.log(r.size) / self.v)), BOA_ETA_MAX)
        r_reg = r if self.eta.max() > BOA_ETA_OBSERVED else r - self.eta * r * r
        self.r_reg = self.r_reg + r_reg


def agaci(kind: np.ndarray, index: NDArrayInt, jstar: NDArrayInt, n2: NDArrayInt, score: NDArrayFloat,
          alphas: NDArrayFloat, gammas: tuple[float, ...], experts: list | None = None) -> tuple[NDArrayFloat, NDArrayBool]:
    """AgACI over the expert rates ``gammas``; ``experts``, if given, receives per alpha the experts' (clipped)
    levels and coverage at every creation, (n, m) each."""
    n, m = jstar.size, len(gammas)
    g = np.asarray(gammas, dtype=np.float64)
    level, cov = np.zeros((len(alphas), n)), np.zeros((len(alphas), n), bool)
    for a, alpha in enumerate(alphas):
        alpha_k = np.full(m, float(alpha))
        boa = _BOA(m)
        expert_level = np.zeros((n, m))  # each expert's clipped level at each instance's creation
        expert_cov = np.zeros((n, m), bool)
        for k, i in zip(kind.tolist(), index.tolist()):
            if k == CREATION:
                raw = 1.0 - alpha_k
                expert_level[i] = np.clip(raw, 0.0, 1.0)
                expert_cov[i] = [covered_at(v, jstar[i], n2[i], score[i]) for v in raw.tolist()]
                level[a, i] = boa.aggregate(expert_level[i])
                cov[a, i] = covered_at(level[a, i], jstar[i], n2[i], score[i])
            else:
                boa.update(expert_level[i], level[a, i], float(alpha) - (0.0 if cov[a, i] else 1.0))
                alpha_k = alpha_k + g * (float(alpha) - np.where(expert_cov[i], 0.0, 1.0))
        if experts is not None:
            experts.append((expert_level, expert_cov))
    return level, cov
