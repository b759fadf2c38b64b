"""The hybrid controller's planner: the MPC's session LP with a learned value of the SoC it leaves after the step.

At hour t the MPC solves the session LP over the hours t .. t_d - 1 on psi_t and the forecast of the hours after
it, and plays the plan's first action. The plan values a unit of SoC left after this step at what the rest of the
plan makes of it on the forecast. That is not what it is worth to a controller that replans every hour on prices
that turn out otherwise. The hybrid corrects it: the LP's objective gains the linear term ``w * SoC_{t+1}``
(:meth:`SessionLP.solve` ``next_soc_value``), with w the learned correction (reward per unit of SoC) at the
post-decision state's features (:func:`post_features`). The LP stays exact; with w = 0 the hybrid is the MPC.

Learning w (:meth:`HybridPlanner.soc_value_samples`): on an EV's own training session, at each step k of the
hybrid's own path, the SoC after the step is moved by -eps and +eps, and the hybrid replays the rest of the session
from each on the session's real prices, earning G- and G+ (:meth:`HybridPlanner.rollout_gain`). Beside them, the LP's
own values of the same two SoCs on the forecast made at k, V- and V+. The sample is

    y = ((G+ - G-) - (V+ - V-)) / (s+ - s-)

what a unit of SoC after step k turned out to be worth to the hybrid, minus what the plan thought. Its mean given
the features is the correction; :mod:`fedcharge.learner.soc_value` fits a network to it, and each round the
hybrid whose path the samples follow is the one the federation has learned so far (approximate policy iteration).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pandas as pd

from fedcharge.config import Config
from fedcharge.planning.lp import FirstStep, SessionLP, SoCValueCurve
from fedcharge.session import Session

#: the features of the post-decision state w is a function of, in order (:func:`post_features`)
FEATURES = ("hours_left", "hour_sin", "hour_cos", "soc", "soc_departure", "soc_anxiety", "hours_to_anxious",
            "price_now", "forecast_mean", "forecast_min", "forecast_max", "forecast_next")
#: a correction network: features (B, len(FEATURES)) -> w (B,), reward per unit of SoC
SoCValueFn = Callable[[np.ndarray], np.ndarray]
#: the SoC move of a sample, fraction of capacity (each side)
SOC_STEP = 0.05
#: two replays whose SoCs differ by no more than this at the same step are taken to go on identically
MERGED_SOC = 1e-9


def post_features(session: Session, k: int, soc_next: float, prices_usd_per_mwh: np.ndarray,
                  price_mean_usd_per_mwh: float, price_std_usd_per_mwh: float) -> np.ndarray:
    """The features (:data:`FEATURES`, float32) of the post-decision state of step ``k``: what is known at hour
    t = t_a + k once the action is chosen. Hours are counted from t + 1 (over 24 h); prices are normalised as
    (p - mean) / std.

    Args:
        session: the session; ``soc_next``: SoC_{t+1}.
        prices_usd_per_mwh: (T - k,) psi_t and the forecast of the hours t + 1 .. t_d - 1 (as the LP plans on);
            needs k < T - 1.
    """
    T = session.duration_h
    if not 0 <= k < T - 1:
        raise ValueError(f"post_features needs a step with a later one: k={k}, session of {T} steps")
    p = (np.asarray(prices_usd_per_mwh, dtype=np.float64) - price_mean_usd_per_mwh) / price_std_usd_per_mwh
    future = p[1:]
    if session.start_time:
        hour = (pd.Timestamp(session.start_time).hour + k + 1) % 24
        sin, cos = np.sin(2 * np.pi * hour / 24), np.cos(2 * np.pi * hour / 24)
    else:  # a session not tied to a date: no hour of day
        sin = cos = 0.0
    inside, socx = session.anxiety_targets(np.array([k + 1]))
    to_anxious = max(session.anxious_h - (session.arrival_h + k + 1), 0)
    return np.array([(T - k - 1) / 24.0, sin, cos, soc_next, session.soc_departure,
                     float(socx[0]) if inside[0] else 0.0, to_anxious / 24.0, p[0], future.mean(), future.min(),
                     future.max(), future[0]], dtype=np.float32)


class HybridPlanner:
    """The MPC with a learned value of the SoC after the step (see the module docstring).

    Args:
        config: the run's config (the battery and reward of the LP).
        forecaster: ``(session, k) -> psi_{t+1} .. psi_{t_d - 1}``, causal (the MPC's
            :class:`~fedcharge.planning.forecast.ModelForecaster`).
        price_mean_usd_per_mwh, price_std_usd_per_mwh: the features' price scaling (the env's).
        soc_value: the correction network (None: w = 0, the MPC itself).
    """

    def __init__(self, config: Config, forecaster: Callable[[Session, int], np.ndarray],
                 price_mean_usd_per_mwh: float, price_std_usd_per_mwh: float,
                 soc_value: SoCValueFn | None = None) -> None:
        self.lp = SessionLP(config)
        self.forecaster = forecaster
        self.price_mean_usd_per_mwh = float(price_mean_usd_per_mwh)
        self.price_std_usd_per_mwh = float(price_std_usd_per_mwh)
        self.soc_value = soc_value
        self.segments = int(config.hybrid.soc_segments)
        self.solves = 0
        self.solve_time_s = 0.0
        self._targets_of: Session | None = None
        self._targets_at: tuple[np.ndarray, np.ndarray] = (np.zeros(0, dtype=bool), np.zeros(0))

    def prices(self, session: Session, k: int) -> np.ndarray:
        """(T - k,) $/MWh: psi_t (known) and the forecast of the hours after it, as the plan of step k sees them."""
        return np.concatenate([[session.session_prices_usd_per_mwh[k]], self.forecaster(session, k)])

    def _solve(self, session: Session, k: int, soc: float, prices: np.ndarray,
               w: float | SoCValueCurve = 0.0) -> FirstStep:
        first = self.lp.solve_first(session, k, soc, prices, next_soc_value=w)
        self.solves += 1
        self.solve_time_s += first.solve_time_s
        return first

    def plan(self, session: Session, k: int, soc: float, prices: np.ndarray | None = None) -> FirstStep:
        """The first step of the plan of step ``k`` from SoC ``soc``: the MPC's, then, where there is a later step
        and a network, re-solved with w at the MPC's SoC after the step (w is taken as constant over the step's
        SoCs); with ``hybrid.soc_segments`` N > 0 instead one solve with w as a concave piecewise-linear value
        over the step's reachable SoCs (:meth:`value_curve`). ``prices``: :meth:`prices` of step k, where the
        caller has them."""
        prices = self.prices(session, k) if prices is None else prices
        if self.soc_value is None or k >= session.duration_h - 1:
            return self._solve(session, k, soc, prices)
        if self.segments:
            return self._solve(session, k, soc, prices, self.value_curve(session, k, soc, prices))
        first = self._solve(session, k, soc, prices)
        x = post_features(session, k, first.soc_next, prices, self.price_mean_usd_per_mwh, self.price_std_usd_per_mwh)
        w = float(np.asarray(self.soc_value(x[None, :])).reshape(-1)[0])
        return self._solve(session, k, soc, prices, w)

    def value_curve(self, session: Session, k: int, soc: float, prices: np.ndarray) -> SoCValueCurve:
        """w over the SoCs step ``k`` can reach from ``soc``: N equal segments between the lowest and the highest,
        each at w of its midpoint, made non-increasing (the closest such slopes, pool-adjacent-violators), so the
        LP takes it exactly; the end segments reach down to SoC 0 and up to 1."""
        # scipy.optimize: ~0.4 s to import, only where a run plays the segments
        from scipy.optimize import isotonic_regression

        mdp, soc_value = self.lp.mdp, self.soc_value
        assert soc_value is not None, "a value curve needs the correction network"
        low = float(mdp.next_soc(soc, float(mdp.project(mdp.a_min, soc))))
        high = float(mdp.next_soc(soc, float(mdp.project(mdp.a_max, soc))))
        inner = np.linspace(low, high, self.segments + 1)
        mid = (inner[:-1] + inner[1:]) / 2
        X = np.stack([post_features(session, k, float(m), prices, self.price_mean_usd_per_mwh,
                                    self.price_std_usd_per_mwh) for m in mid])
        slopes = isotonic_regression(np.asarray(soc_value(X), dtype=np.float64).reshape(-1), increasing=False).x
        if high <= low:  # the step reaches one SoC only: one segment
            return SoCValueCurve(np.array([0.0, 1.0]), slopes[:1])
        return SoCValueCurve(np.concatenate([[0.0], inner[1:-1], [1.0]]), slopes)

    def act(self, session: Session, k: int, soc: float) -> float:
        """a_t, fraction of capacity: the first action of :meth:`plan`, as the environment applies it."""
        return self.plan(session, k, soc).action

    def _targets(self, session: Session) -> tuple[np.ndarray, np.ndarray]:
        """The session's anxiety targets at every step (inside, SoC_x), computed once per session."""
        if self._targets_of is not session:
            self._targets_of, self._targets_at = session, session.anxiety_targets(np.arange(session.duration_h))
        return self._targets_at

    def _step(self, session: Session, j: int, soc: float, action: float | None = None) -> tuple[float, float]:
        """(reward, SoC_{t+1}) of step ``j`` from ``soc`` on the session's real prices, by the MDP's own arithmetic
        (:meth:`ChargingMDP.step`); ``action`` None: the hybrid's own."""
        inside, socx = self._targets(session)
        a = self.act(session, j, soc) if action is None else action
        step = self.lp.mdp.step(a, soc, float(session.session_prices_usd_per_mwh[j]), float(socx[j]),
                                float(session.soc_departure), inside=bool(inside[j]), last=j == session.duration_h - 1)
        return float(sum(step.reward)), float(step.soc_next)

    def rollout(self, session: Session, k: int, soc: float) -> float:
        """The reward the hybrid earns on steps ``k .. T-1`` from SoC ``soc`` on the session's real prices."""
        total = 0.0
        for j in range(k, session.duration_h):
            reward, soc = self._step(session, j, soc)
            total += reward
        return total

    def rollout_gain(self, session: Session, k: int, soc_low: float, soc_high: float) -> float:
        """``rollout(k, soc_high) - rollout(k, soc_low)``, the two replays played side by side: once they reach the
        same SoC (to :data:`MERGED_SOC`) at the same step, the hybrid plays the rest identically from both (it is
        deterministic), so the replay stops there."""
        gain = 0.0
        for j in range(k, session.duration_h):
            if abs(soc_high - soc_low) <= MERGED_SOC:
                break
            (r_high, soc_high), (r_low, soc_low) = self._step(session, j, soc_high), self._step(session, j, soc_low)
            gain += r_high - r_low
        return gain

    def soc_value_samples(self, session: Session, soc_step: float = SOC_STEP) -> tuple[np.ndarray, np.ndarray]:
        """Samples of the correction along the hybrid's own path through ``session`` (module docstring):
        features (n, len(FEATURES)) float32 and targets (n,) float32, reward per unit of SoC, one per step
        with a later one (n = T - 1)."""
        if not 0 < soc_step <= 0.5:
            raise ValueError(f"soc_step must be in (0, 0.5], got {soc_step}")
        T = session.duration_h
        X = np.zeros((max(T - 1, 0), len(FEATURES)), dtype=np.float32)
        y = np.zeros(max(T - 1, 0), dtype=np.float32)
        soc = float(session.soc_arrival)
        for k in range(T - 1):
            prices = self.prices(session, k)
            first = self.plan(session, k, soc, prices)
            s_next = first.soc_next
            lo, hi = max(s_next - soc_step, 0.0), min(s_next + soc_step, 1.0)
            gain = self.rollout_gain(session, k + 1, lo, hi)
            later = prices[1:]  # the plan of step k's view of the hours after it
            planned = (self._solve(session, k + 1, hi, later).objective
                       - self._solve(session, k + 1, lo, later).objective)
            X[k] = post_features(session, k, s_next, prices, self.price_mean_usd_per_mwh, self.price_std_usd_per_mwh)
            y[k] = (gain - planned) / (hi - lo)
            _, soc = self._step(session, k, soc, first.action)
        return X, y
