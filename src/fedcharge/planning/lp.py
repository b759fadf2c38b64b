"""The perfect-foresight optimum of one session: a linear program solved with HiGHS.

The LP maximises exactly the reward of the MDP (:class:`fedcharge.mdp.ChargingMDP`, the
arithmetic of :class:`fedcharge.env.EVChargingEnv`) over the steps ``k0 .. T-1`` of a session
(``k0 = 0``: the whole session), starting from SoC ``s`` at step ``k0``, with the prices ``psi_j`` of
those steps (the real ones for the optimum; a forecast for MPC)::

    max  sum_j c(psi_j) * a_j  -  sigma_x * sum_{j in A} u_j  -  sigma_d * v
    s.t. s_{j+1} = s_j + eta * a_j                 (j = 0 .. m-1, s_0 = s fixed)
         a_min <= a_j <= a_max,   0 <= s_j <= 1
         u_j >= SoC_x(k0 + j) - s_j,  u_j >= 0     (j in A: steps with t >= t_x, j >= 1)
         v   >= SoC_d - s_m,          v   >= 0

with ``m = T - k0``, ``c(psi) = -sigma_p * psi * price_scale`` the MDP's price coefficient
(:meth:`~fedcharge.mdp.ChargingMDP.price_coefficient`) and ``SoC_x`` computed exactly as the
environment does (:meth:`fedcharge.session.Session.anxiety_targets`). Every coefficient comes from
the MDP; a plan's reward is recomputed by the MDP's own step (:meth:`SessionLP.evaluate_plan`). The
anxiety penalty of step ``k0`` itself depends only on the fixed ``s`` and is a
constant of the objective. Every LP-feasible action is left untouched by the
environment's projection (it keeps SoC in [0, 1] by construction), and every action
sequence the environment can play is LP-feasible after projection, so

* replaying :attr:`LPSolution.actions` through the environment gives
  :attr:`LPSolution.objective` (to solver precision, ~1e-9), and
* no controller — causal or not — can score more on the session than the optimum.

With battery wear or a physical round trip (:class:`~fedcharge.mdp.ChargingMDP`) the action is split into
charging ``a+ >= 0`` and discharging ``a- >= 0`` (``a = a+ - a-``, wear on ``a+ + a-``, dynamics
``s' = s + eta a+ - a- / eta_d``); a physical round trip adds a binary switch per step so that a step
never does both (which would burn energy no single action can), a small mixed-integer program that
HiGHS solves as well (docs/model.md §8).

HiGHS is called through ``highspy`` (one ``Highs`` object reused across solves);
``scipy.optimize.linprog(method="highs")`` is the fallback where highspy is missing.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from fedcharge.config import Config
from fedcharge.mdp import ChargingMDP, RewardParts
from fedcharge.session import Session

try:  # pragma: no cover - the import itself
    import highspy

    _HAVE_HIGHSPY = True
except ImportError:  # pragma: no cover
    _HAVE_HIGHSPY = False


_BANNER_SHOWN = False

#: a sparse LP as :meth:`SessionLP._build` makes it: ``(c, lo, hi, rows, cols, vals, rlo, rhi, const, integer)``
LPArrays = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                 float, np.ndarray]


def _new_highs() -> highspy.Highs:
    """A silent ``highspy.Highs``: the first one made in a process prints HiGHS's banner to
    the C-level stdout, which would land in the middle of the CLI's tables."""
    global _BANNER_SHOWN
    if _BANNER_SHOWN:
        return highspy.Highs()  # type: ignore[no-untyped-call]  # highspy's Highs.__init__ lacks "-> None"
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            h = highspy.Highs()  # type: ignore[no-untyped-call]  # highspy's Highs.__init__ lacks "-> None"
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        _BANNER_SHOWN = True
    return h


@dataclass(frozen=True)
class LPSolution:
    """Optimal plan of steps ``k0 .. T-1``.

    Attributes:
        actions: (m,) a_j, fraction of capacity (applied as is by the environment).
        soc: (m + 1,) SoC at the start of each step and at departure (``soc[0]`` = s).
        objective: the LP's optimal value as HiGHS reports it, as a reward (price +
            anxiety + departure of those steps, including the constant anxiety term of
            step ``k0``).
        reward: the reward's parts (:class:`~fedcharge.mdp.RewardParts`) recomputed from ``actions``
            by the MDP's step; their sum equals ``objective`` to solver precision.
        solve_time_s: wall time of the HiGHS call.
    """

    actions: np.ndarray
    soc: np.ndarray
    objective: float
    reward: RewardParts
    solve_time_s: float


class SoCValueCurve(NamedTuple):
    """A concave piecewise-linear value of the SoC after the plan's first step, added to the LP's objective:
    ``slopes[i]`` (reward per unit of SoC, non-increasing) on ``breaks[i] .. breaks[i + 1]`` (SoC, from 0 to 1).
    The LP takes it exactly: one column per segment and one row (``s_1`` = the segments' sum)."""

    breaks: np.ndarray  #: (n + 1,) SoC, increasing, 0 .. 1
    slopes: np.ndarray  #: (n,) reward per unit of SoC, non-increasing


class FirstStep(NamedTuple):
    """The first step of a plan (:meth:`SessionLP.solve_first`)."""

    action: float  #: a_{k0} as the environment applies it, fraction of capacity
    soc_next: float  #: SoC after it
    objective: float  #: the plan's reward over steps k0 .. T-1 (as :attr:`LPSolution.objective`)
    solve_time_s: float  #: wall time of the HiGHS call


def anxiety_targets(session: Session, steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(inside, SoC_x) at arrival-relative steps ``k`` (:meth:`Session.anxiety_targets`)."""
    return session.anxiety_targets(steps)


class SessionLP:
    """Builds and solves the session LP; reuse one instance for many solves (MPC)."""

    def __init__(self, config: Config | None = None, backend: str | None = None) -> None:
        self.mdp = ChargingMDP.from_config(config if config is not None else Config())
        if backend is None:
            backend = "highspy" if _HAVE_HIGHSPY else "scipy"
        if backend not in ("highspy", "scipy"):
            raise ValueError(f"backend must be 'highspy' or 'scipy', got {backend!r}")
        if backend == "highspy" and not _HAVE_HIGHSPY:
            raise ImportError("highspy is not installed; use backend='scipy'")
        self.backend = backend
        self._h = None
        if backend == "highspy":
            self._h = _new_highs()
            self._h.setOptionValue("output_flag", False)
            self._h.setOptionValue("solver", "simplex")
            self._h.setOptionValue("primal_feasibility_tolerance", 1e-10)
            self._h.setOptionValue("dual_feasibility_tolerance", 1e-10)

    # ------------------------------------------------------------------ model
    @property
    def split(self) -> bool:
        """Whether the action is split into charging a+ >= 0 and discharging a- >= 0 (a = a+ - a-): the
        MDP has wear (a cost of |a|) or a physical round trip (eta charging, 1 / eta_d discharging)."""
        return self.mdp.physical or self.mdp.degradation_usd_per_mwh > 0

    def _build(self, session: Session, k0: int, soc: float, prices: np.ndarray) -> LPArrays:
        """Sparse LP in 'minimise c.x, row_lo <= A x <= row_hi, lo <= x <= hi' form: ``(c, lo, hi, rows,
        cols, vals, rlo, rhi, const, integer)``, ``integer`` the columns that must be integral (a physical
        round trip's charge / discharge switch), columns ``0 .. m-1`` the actions (split: ``a+`` there and
        ``a-`` at ``m .. 2m-1``)."""
        T = session.duration_h
        m = T - k0
        mdp = self.mdp
        eta = mdp.efficiency
        split, physical = self.split, mdp.physical
        inside, socx = session.anxiety_targets(np.arange(k0, T))
        anx_j = [j for j in range(1, m) if inside[j]]
        n_a = 2 * m if split else m
        n_s, n_u = m, len(anx_j)
        ia = 0  # a_j -> ia + j (split: a+_j -> ia + j, a-_j -> ia + m + j)
        is_ = n_a  # s_{j+1} -> is_ + j   (j = 0..m-1)
        iu = is_ + m
        iv = iu + n_u
        iz = iv + 1  # physical: the switch z_j (1: charging) -> iz + j
        n = iz + (m if physical else 0)
        c = np.zeros(n)
        price = mdp.price_coefficient(prices)  # HiGHS minimises minus the reward
        if split:
            wear = mdp.wear_coefficient  # <= 0: the reward per unit of |a|
            c[ia : ia + m] = -price - wear
            c[ia + m : ia + 2 * m] = price - wear
        else:
            c[ia : ia + m] = -price
        c[iu : iu + n_u] = mdp.sigma_x
        c[iv] = mdp.sigma_d
        a_lo = [np.zeros(2 * m)] if split else [np.full(m, mdp.a_min)]
        a_hi = [np.concatenate([np.full(m, mdp.a_max), np.full(m, -mdp.a_min)])] if split else [np.full(m, mdp.a_max)]
        lo = np.concatenate(a_lo + [np.zeros(n_s), np.zeros(n_u), [0.0], np.zeros(n - iz)])
        hi = np.concatenate(a_hi + [np.ones(n_s), np.full(n_u, np.inf), [np.inf], np.ones(n - iz)])
        rows, cols, vals, rlo, rhi = [], [], [], [], []
        r = 0
        # dynamics: s_{j+1} - s_j - eta a_j = 0 (s_0 = soc constant); split: - eta a+_j + k_d a-_j with
        # k_d = mdp.soc_per_discharge (1 / eta_d physical, else eta)
        k_d = mdp.soc_per_discharge
        for j in range(m):
            rows += [r, r]
            cols += [is_ + j, ia + j]
            vals += [1.0, -eta]
            if split:
                rows.append(r)
                cols.append(ia + m + j)
                vals.append(k_d)
            rhs = soc if j == 0 else 0.0
            if j > 0:
                rows.append(r)
                cols.append(is_ + j - 1)
                vals.append(-1.0)
            rlo.append(rhs)
            rhi.append(rhs)
            r += 1
        # physical round trip: charge or discharge in a step, never both: a+_j <= a_max z_j,
        # a-_j <= -a_min (1 - z_j)
        for j in range(m if physical else 0):
            rows += [r, r, r + 1, r + 1]
            cols += [ia + j, iz + j, ia + m + j, iz + j]
            vals += [1.0, -mdp.a_max, 1.0, -mdp.a_min]
            rlo += [-np.inf, -np.inf]
            rhi += [0.0, -mdp.a_min]
            r += 2
        # anxiety epigraph: u_j + s_j >= SoC_x(k0 + j)   (s_j is variable is_ + j - 1)
        for q, j in enumerate(anx_j):
            rows += [r, r]
            cols += [iu + q, is_ + j - 1]
            vals += [1.0, 1.0]
            rlo.append(float(socx[j]))
            rhi.append(np.inf)
            r += 1
        # departure epigraph: v + s_m >= SoC_d
        rows += [r, r]
        cols += [iv, is_ + m - 1]
        vals += [1.0, 1.0]
        rlo.append(float(session.soc_departure))
        rhi.append(np.inf)
        r += 1
        const = mdp.reward_anxiety(float(socx[0]), soc, inside=bool(inside[0]))
        integer = np.arange(iz, n)
        return (c, lo, hi, np.array(rows), np.array(cols), np.array(vals), np.array(rlo), np.array(rhi), const,
                integer)

    def _actions(self, x: np.ndarray, m: int) -> np.ndarray:
        """The m actions of a solution vector (split: a+ - a-), clipped to the box (solver round-off)."""
        a = x[:m] - x[m : 2 * m] if self.split else x[:m]
        clipped: np.ndarray = np.clip(a, self.mdp.a_min, self.mdp.a_max) + 0.0  # + 0.0: no negative zeros
        return clipped

    # ------------------------------------------------------------------ solve
    def solve(
        self,
        session: Session,
        k0: int = 0,
        soc: float | None = None,
        prices_usd_per_mwh: np.ndarray | None = None,
        next_soc_value: float | SoCValueCurve = 0.0,
    ) -> LPSolution:
        """Optimal plan of steps ``k0 .. T-1`` from SoC ``soc`` (default: the session's arrival SoC).

        ``prices_usd_per_mwh``: the m = T - k0 prices of those steps (default: the
        session's real prices, i.e. perfect foresight).

        ``next_soc_value`` w (reward per unit of SoC): the objective gains ``w * s_1``, a value of the SoC
        left after step ``k0`` on top of what the rest of the plan makes of it (the hybrid controller's
        learned correction, :mod:`fedcharge.planning.hybrid`); linear, so the LP stays exact. A
        :class:`SoCValueCurve` instead: that concave piecewise-linear value of ``s_1``, exact as well. The
        solution's ``objective`` is the plan's reward without that term.
        """
        T = session.duration_h
        if not (0 <= k0 < T):
            raise ValueError(f"k0={k0} outside the session's steps 0..{T - 1}")
        soc = float(session.soc_arrival if soc is None else soc)
        if not (0.0 <= soc <= 1.0):
            raise ValueError(f"soc={soc} outside [0, 1]")
        if prices_usd_per_mwh is None:
            prices = session.session_prices_usd_per_mwh[k0:]
        else:
            prices = np.asarray(prices_usd_per_mwh, dtype=np.float64)
        m = T - k0
        if prices.shape != (m,):
            raise ValueError(f"need {m} prices for steps {k0}..{T - 1}, got shape {prices.shape}")
        x, objective, dt = self._solve_plan(session, k0, soc, prices, next_soc_value)
        return self.evaluate_plan(session, k0, soc, prices, self._actions(x, m), dt, objective)

    def solve_first(self, session: Session, k0: int, soc: float, prices_usd_per_mwh: np.ndarray,
                    next_soc_value: float | SoCValueCurve = 0.0) -> FirstStep:
        """:meth:`solve`'s first step only, without replaying the whole plan: the action as the environment
        applies it, the SoC after it and the plan's objective (the same numbers as ``solve``'s ``actions[0]``,
        ``soc[1]`` and ``objective``). For controllers that replan every hour."""
        soc = float(soc)
        prices = np.asarray(prices_usd_per_mwh, dtype=np.float64)
        m = session.duration_h - k0
        if not (0 <= k0 < session.duration_h) or prices.shape != (m,) or not (0.0 <= soc <= 1.0):
            raise ValueError(f"solve_first: step {k0} of a {session.duration_h}-step session, SoC {soc}, "
                             f"{prices.shape} prices (need ({m},))")
        x, objective, dt = self._solve_plan(session, k0, soc, prices, next_soc_value)
        a = float(self.mdp.project(float(self._actions(x, m)[0]), soc))
        return FirstStep(a, float(self.mdp.next_soc(soc, a)), objective, dt)

    def _solve_plan(self, session: Session, k0: int, soc: float, prices: np.ndarray,
                    next_soc_value: float | SoCValueCurve) -> tuple[np.ndarray, float, float]:
        """The LP's solution vector, the plan's reward (without the ``next_soc_value`` term) and HiGHS's time."""
        c, lo, hi, rows, cols, vals, rlo, rhi, const, integer = self._build(session, k0, soc, prices)
        n = c.size
        s1 = 2 * (session.duration_h - k0) if self.split else session.duration_h - k0  # s_1's column (_build)
        if isinstance(next_soc_value, SoCValueCurve):  # a column per segment, s_1 - their sum = 0
            breaks, slopes = (np.asarray(v, dtype=np.float64) for v in next_soc_value)
            if (breaks.shape != (slopes.size + 1,) or not np.isfinite(slopes).all() or np.any(np.diff(slopes) > 0)
                    or breaks[0] != 0.0 or breaks[-1] != 1.0 or np.any(np.diff(breaks) <= 0)):
                raise ValueError("next_soc_value: a curve needs breaks 0 .. 1, increasing, and one finite, "
                                 "non-increasing slope per segment")
            q = slopes.size
            added = np.concatenate([np.zeros(n), slopes])
            c = np.concatenate([c, np.zeros(q)])
            lo, hi = np.concatenate([lo, np.zeros(q)]), np.concatenate([hi, np.diff(breaks)])
            rows = np.concatenate([rows, np.full(q + 1, rlo.size)])
            cols = np.concatenate([cols, [s1], n + np.arange(q)])
            vals = np.concatenate([vals, [1.0], -np.ones(q)])
            rlo, rhi = np.append(rlo, 0.0), np.append(rhi, 0.0)
        else:
            w = float(next_soc_value)
            if not np.isfinite(w):
                raise ValueError(f"next_soc_value must be finite, got {w}")
            added = np.zeros(n)
            added[s1] = w
        t0 = time.perf_counter()
        x, min_value = self._solve(c - added, lo, hi, rows, cols, vals, rlo, rhi, integer)  # HiGHS minimises -reward
        return x[:n], const - min_value - float(added @ x), time.perf_counter() - t0

    def solve_scenarios(self, session: Session, k0: int, soc: float, price_paths: np.ndarray) -> tuple[float, float]:
        """Two-stage stochastic version of :meth:`solve` for scenario MPC.

        ``price_paths`` (S, m): S price scenarios of steps ``k0 .. T-1`` (the first column is
        the known psi_t). Maximises the mean over the scenarios of the session LP's objective,
        one copy of the LP per scenario, with one shared first action (non-anticipativity:
        the action taken now cannot depend on which scenario comes true; later actions may).
        Returns (the first action, the mean objective).
        """
        paths = np.atleast_2d(np.asarray(price_paths, dtype=np.float64))
        m = session.duration_h - k0
        if paths.ndim != 2 or paths.shape[1] != m or paths.shape[0] < 1:
            raise ValueError(f"need price paths of shape (S, {m}) for steps {k0}..{session.duration_h - 1}, "
                             f"got {paths.shape}")
        S = paths.shape[0]
        blocks = [self._build(session, k0, float(soc), p) for p in paths]
        n, nr = blocks[0][0].size, blocks[0][6].size
        firsts = [0, m] if self.split else [0]  # the first action's columns (split: a+_0 and a-_0)
        c = np.concatenate([b[0] for b in blocks]) / S
        lo = np.concatenate([b[1] for b in blocks])
        hi = np.concatenate([b[2] for b in blocks])
        rows = [b[3] + i * nr for i, b in enumerate(blocks)]
        cols = [b[4] + i * n for i, b in enumerate(blocks)]
        vals = [b[5] for b in blocks]
        rlo = [b[6] for b in blocks]
        rhi = [b[7] for b in blocks]
        # a_0 of scenario i equals a_0 of scenario 0 (the first action's columns of each block)
        na = np.arange(1, S)
        for q, col in enumerate(firsts):
            r0 = S * nr + q * (S - 1) + na - 1
            rows += [r0, r0]
            cols += [na * n + col, np.full(S - 1, col, dtype=np.int64)]
            vals += [np.ones(S - 1), -np.ones(S - 1)]
            rlo.append(np.zeros(S - 1))
            rhi.append(np.zeros(S - 1))
        integer = np.concatenate([b[9] + i * n for i, b in enumerate(blocks)])
        x, min_value = self._solve(c, lo, hi, np.concatenate(rows), np.concatenate(cols), np.concatenate(vals),
                                   np.concatenate(rlo), np.concatenate(rhi), integer)
        a0 = float(self._actions(x, m)[0])
        return a0, float(blocks[0][8] - min_value)

    def evaluate_plan(self, session: Session, k0: int, soc: float, prices: np.ndarray, a: np.ndarray,
                      solve_time_s: float, objective: float) -> LPSolution:
        """The plan ``a`` (m actions from step ``k0``, SoC ``soc``) replayed by the MDP's own step
        (projection, reward parts, SoC update) on ``prices`` ($/MWh, shape (m,))."""
        mdp = self.mdp
        m = a.size
        inside, socx = session.anxiety_targets(np.arange(k0, k0 + m))
        s = np.empty(m + 1)
        s[0] = soc
        applied = np.empty(m)
        sums = [0.0] * len(RewardParts._fields)
        for j in range(m):
            step = mdp.step(float(a[j]), float(s[j]), float(prices[j]), float(socx[j]), float(session.soc_departure),
                            inside=bool(inside[j]), last=j == m - 1)
            applied[j], s[j + 1] = step.action, step.soc_next
            sums = [total + part for total, part in zip(sums, step.reward)]
        return LPSolution(applied, s, float(objective), RewardParts(*sums), solve_time_s)

    def _solve(self, c: np.ndarray, lo: np.ndarray, hi: np.ndarray, rows: np.ndarray, cols: np.ndarray,
               vals: np.ndarray, rlo: np.ndarray, rhi: np.ndarray, integer: np.ndarray) -> tuple[np.ndarray, float]:
        """The backend's solution and optimal value; ``integer``: columns that must be integral."""
        if self.backend == "highspy":
            return self._solve_highspy(c, lo, hi, rows, cols, vals, rlo, rhi, integer)
        if len(integer):
            raise RuntimeError("battery.discharge_efficiency (a physical round trip) needs highspy: the plan "
                               "switches between charging and discharging (a mixed-integer program)")
        return self._solve_scipy(c, lo, hi, rows, cols, vals, rlo, rhi)

    def _solve_highspy(self, c: np.ndarray, lo: np.ndarray, hi: np.ndarray, rows: np.ndarray, cols: np.ndarray,
                       vals: np.ndarray, rlo: np.ndarray, rhi: np.ndarray, integer: np.ndarray | tuple[int, ...] = (),
                       ) -> tuple[np.ndarray, float]:
        h = self._h
        assert h is not None, "the highspy backend has a Highs object"
        n, nr = c.size, rlo.size
        order = np.lexsort((rows, cols))
        rows, cols, vals = rows[order], cols[order], vals[order]
        start = np.searchsorted(cols, np.arange(n + 1)).astype(np.int32)
        inf = highspy.kHighsInf
        lp = highspy.HighsLp()
        lp.num_col_ = n
        lp.num_row_ = nr
        lp.col_cost_ = c
        lp.col_lower_ = lo
        lp.col_upper_ = np.where(np.isinf(hi), inf, hi)
        lp.row_lower_ = rlo
        lp.row_upper_ = np.where(np.isinf(rhi), inf, rhi)
        lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
        lp.a_matrix_.start_ = start
        lp.a_matrix_.index_ = rows.astype(np.int32)
        lp.a_matrix_.value_ = vals
        if len(integer):
            kinds = [highspy.HighsVarType.kContinuous] * n
            for j in integer:
                kinds[int(j)] = highspy.HighsVarType.kInteger
            lp.integrality_ = kinds
        h.clearModel()
        h.passModel(lp)
        h.run()
        status = h.getModelStatus()
        if status != highspy.HighsModelStatus.kOptimal:
            raise RuntimeError(f"HiGHS did not solve the session LP: {h.modelStatusToString(status)}")
        return np.asarray(h.getSolution().col_value, dtype=np.float64), float(h.getInfo().objective_function_value)

    @staticmethod
    def _solve_scipy(c: np.ndarray, lo: np.ndarray, hi: np.ndarray, rows: np.ndarray, cols: np.ndarray,
                     vals: np.ndarray, rlo: np.ndarray, rhi: np.ndarray) -> tuple[np.ndarray, float]:
        # local: scipy.optimize (~0.3 s to import) serves only this fallback backend
        from scipy.optimize import linprog
        from scipy.sparse import coo_matrix

        A = coo_matrix((vals, (rows, cols)), shape=(rlo.size, c.size)).tocsr()
        eq = rlo == rhi
        ge = ~eq
        res = linprog(
            c,
            A_ub=-A[ge] if ge.any() else None,
            b_ub=-rlo[ge] if ge.any() else None,
            A_eq=A[eq],
            b_eq=rlo[eq],
            bounds=list(zip(lo, [None if np.isinf(v) else v for v in hi])),
            method="highs",
        )
        if res.status != 0:
            raise RuntimeError(f"HiGHS (scipy) did not solve the session LP: {res.message}")
        return np.asarray(res.x, dtype=np.float64), float(res.fun)


def solve_session(session: Session, config: Config | None = None) -> LPSolution:
    """Perfect-foresight optimum of a whole session (convenience wrapper)."""
    return SessionLP(config).solve(session)
