"""Scoring the sessions controllers played (docs/model.md §8): shares, the reward's parts, intervals,
and a fleet's EV-by-EV spread.

Per session (:mod:`fedcharge.evaluation.play`): reward and its three parts, cost in $ (sum of price x energy, negative =
net revenue), energy charged and discharged (kWh, energy through the charger as the
environment bills it), unmet SoC at departure max(SoC_d - SoC_T, 0) and the final SoC.

Summary per controller and user type (plus ``all``: every session pooled): the means,
and the headline **share of optimal savings captured**

    share = (mean R_ctrl - mean R_uncontrolled) / (mean R_optimal - mean R_uncontrolled)

computed on the *means* of the group. ``uncontrolled`` and ``optimal`` are therefore
always evaluated. Sessions where the optimum equals uncontrolled (|gap| <= 1e-9, e.g.
an EV that arrives already above SoC_d in a flat-price hour) are counted in
``zero_gap_sessions``; a group whose mean gap is ~0 gets ``share = NaN`` (never a
division by zero).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from fedcharge import metrics as M

#: the learned controllers, each scored against the planners (:meth:`EvaluationResult.policy_differences`)
LEARNED = ("policy", "hybrid")

ZERO_GAP = 1e-9
METRICS = (
    *(m.key for m in M.REWARDS),
    "cost_usd",
    "energy_charged_kwh",
    "energy_discharged_kwh",
    "unmet_soc",
    "soc_final",
)



def share_of_savings(r: float, r_uncontrolled: float, r_optimal: float, eps: float = ZERO_GAP) -> float:
    """(R - R_unc) / (R_opt - R_unc); NaN where the optimum does not beat uncontrolled by > eps."""
    gap = r_optimal - r_uncontrolled
    if not (abs(gap) > eps):
        return float("nan")
    return (r - r_uncontrolled) / gap


def summarize(per_session: pd.DataFrame) -> pd.DataFrame:
    """Means per (controller, user_type) and pooled (``all``), with the share of optimal savings."""
    df = per_session
    if not {"uncontrolled", "optimal"} <= set(df["controller"]):
        raise ValueError("summarize needs the uncontrolled and optimal controllers in the results")
    pooled = df.assign(user_type="all")
    both = pd.concat([df, pooled], ignore_index=True)
    g = both.groupby(["controller", "user_type"], sort=False)
    summary = g[list(METRICS)].mean().reset_index()
    summary.insert(2, "sessions", g.size().to_numpy())
    # zero-gap sessions (optimum == uncontrolled) per user type
    key = ["user_type", "session"]
    unc = df[df.controller == "uncontrolled"].set_index(key)["reward"]
    opt = df[df.controller == "optimal"].set_index(key)["reward"]
    gap = (opt - unc).reset_index(name="gap")
    zero = gap.assign(zero=gap["gap"].abs() <= ZERO_GAP)
    zero_by = zero.groupby("user_type")["zero"].sum().to_dict()
    zero_by["all"] = int(zero["zero"].sum())
    means = summary.set_index(["controller", "user_type"])["reward"]
    shares = []
    for _, row in summary.iterrows():
        ut = row["user_type"]
        shares.append(share_of_savings(row["reward"], means[("uncontrolled", ut)], means[("optimal", ut)]))
    summary["share_of_optimal_savings"] = shares
    summary["zero_gap_sessions"] = [int(zero_by.get(ut, 0)) for ut in summary["user_type"]]
    return summary


@dataclass

class EvaluationResult:
    summary: pd.DataFrame
    per_session: pd.DataFrame
    seconds: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    #: the global model's share by round (:func:`fedcharge.evaluation.runs.learning_curve`), where the evaluation
    #: computed it
    curve: pd.DataFrame | None = None
    #: each EV's share per controller (:func:`ev_shares`), a fleet's evaluation
    fleet: pd.DataFrame | None = None

    def share(self, controller: str, user_type: str) -> float:
        row = self.summary[(self.summary.controller == controller) & (self.summary.user_type == user_type)]
        return float(row["share_of_optimal_savings"].iloc[0])

    def _resampled_means(self, controllers: list[str], user_type: str, level: float, resamples: int,
                         seed: int) -> np.ndarray:
        """Mean rewards of ``controllers``, uncontrolled and optimal (columns in that order) on each of
        ``resamples`` bootstrap draws of the sessions of ``user_type`` (``all``: pooled), seeded."""
        if not 0.0 < level < 1.0:
            raise ValueError(f"level must be in (0, 1), got {level}")
        df = self.per_session if user_type == "all" else self.per_session[self.per_session.user_type == user_type]
        wide = df.pivot_table(index=["user_type", "session"], columns="controller", values="reward")
        for c in controllers:
            if c not in wide or wide.empty:
                raise ValueError(f"no results of controller {c!r} for user type {user_type!r}")
        r = wide[[*controllers, "uncontrolled", "optimal"]].to_numpy()  # (sessions, len(controllers) + 2)
        rng = np.random.default_rng(seed)
        return r[rng.integers(0, len(r), size=(int(resamples), len(r)))].mean(axis=1)

    def share_interval(
        self, controller: str, user_type: str, level: float = 0.95, resamples: int = 2000, seed: int = 0
    ) -> tuple[float, float]:
        """Percentile bootstrap interval of :meth:`share` over the sessions (``user_type="all"``: pooled).

        Each resample draws the sessions with replacement and recomputes the share from the
        mean rewards of ``controller``, uncontrolled and optimal on the *same* drawn sessions;
        it says how much the figure depends on which sessions were drawn. ``(nan, nan)`` where
        a resample's optimum does not beat uncontrolled.
        """
        m = self._resampled_means([controller], user_type, level, resamples, seed)  # (resamples, 3)
        gap = m[:, 2] - m[:, 1]
        if np.any(np.abs(gap) <= ZERO_GAP):
            return float("nan"), float("nan")
        shares = (m[:, 0] - m[:, 1]) / gap
        lo, hi = np.quantile(shares, [(1.0 - level) / 2.0, (1.0 + level) / 2.0])
        return float(lo), float(hi)

    def share_difference_interval(
        self, controller: str, reference: str, user_type: str, level: float = 0.95, resamples: int = 2000,
        seed: int = 0,
    ) -> tuple[float, float, float]:
        """share(controller) - share(reference) and its paired percentile bootstrap interval.

        Paired: each resample draws the sessions once and recomputes both shares on the *same*
        drawn sessions (with uncontrolled and optimal), so what the two controllers have in
        common (which sessions were hard) cancels. Returns (difference, low, high); the
        interval above zero means ``controller`` captures more of the optimal savings than
        ``reference`` beyond what the draw of sessions explains.
        """
        m = self._resampled_means([controller, reference], user_type, level, resamples, seed)  # (resamples, 4)
        diff = self.share(controller, user_type) - self.share(reference, user_type)
        gap = m[:, 3] - m[:, 2]
        if np.any(np.abs(gap) <= ZERO_GAP):
            return diff, float("nan"), float("nan")
        d = (m[:, 0] - m[:, 1]) / gap
        lo, hi = np.quantile(d, [(1.0 - level) / 2.0, (1.0 + level) / 2.0])
        return diff, float(lo), float(hi)

    def policy_differences(self, controller: str = "policy") -> dict[str, dict[str, tuple[float, float, float]]]:
        """share(controller) - share(reference), with its paired 95 % interval, per user type (``all``
        pooled), for each planner reference evaluated beside ``controller`` (a learned one: ``policy`` or
        ``hybrid``): ``{"mpc": {ut: (d, lo, hi)}}``."""
        names = set(self.summary["controller"])
        if controller not in names:
            return {}
        types = list(dict.fromkeys(self.summary["user_type"]))
        return {ref: {ut: self.share_difference_interval(controller, ref, ut) for ut in types}
                for ref in ("mpc", "mpc_prices_only") if ref in names}

    def mean_share_over_types(self, controller: str) -> float:
        s = self.summary[(self.summary.controller == controller) & (self.summary.user_type != "all")]
        return float(s["share_of_optimal_savings"].mean())

    def to_json(self) -> dict[str, Any]:
        def clean(v):
            if isinstance(v, float) and not math.isfinite(v):
                return None
            if isinstance(v, (np.floating,)):
                return clean(float(v))
            if isinstance(v, (np.integer,)):
                return int(v)
            return v

        rows = [{k: clean(v) for k, v in r.items()} for r in self.summary.to_dict(orient="records")]
        controllers = list(dict.fromkeys(self.summary["controller"]))
        return {
            "controllers": controllers,
            "user_types": [u for u in dict.fromkeys(self.summary["user_type"]) if u != "all"],
            "summary": rows,
            "share_mean_over_types": {c: clean(self.mean_share_over_types(c)) for c in controllers},
            # 95 % bootstrap interval of the share over the sessions (see share_interval)
            "share_interval95": {
                c: {u: [clean(v) for v in self.share_interval(c, u)] for u in dict.fromkeys(self.summary["user_type"])}
                for c in controllers
            },
            # policy - planner, paired bootstrap over the same sessions: (difference, low, high)
            **{f"{c}_minus_reference": {ref: {u: [clean(v) for v in d] for u, d in by.items()}
                                        for ref, by in self.policy_differences(c).items()} for c in LEARNED},
            "seconds": self.seconds,
            "notes": self.notes,
        } | ({} if self.fleet is None else {
            "fleet_spread": fleet_spread(self.fleet),
            # every EV the policy leaves worse off than uncontrolled charging or the threshold rule, by id
            "losing_evs": [{k: clean(v) for k, v in r.items()}
                           for r in losing_evs(self.fleet).to_dict(orient="records")]})



def ev_shares(per_session: pd.DataFrame, batteries: pd.DataFrame | None = None) -> pd.DataFrame:
    """Each EV's share of optimal savings per controller: columns ev, user_type, controller, sessions,
    reward, share_of_optimal_savings (NaN where the EV's optimum does not beat uncontrolled), and with
    ``batteries`` (one row per ev) its columns (the EV's capacity_kwh, charger_kw, a_max)."""
    means = per_session.groupby(["ev", "user_type", "controller"], sort=True)["reward"].agg(["mean", "size"])
    rows = []
    for (ev, ut), block in means.groupby(level=[0, 1]):
        by = block.droplevel([0, 1])
        unc, opt = by.loc["uncontrolled", "mean"], by.loc["optimal", "mean"]
        for ctrl, row in by.iterrows():
            rows.append({"ev": int(ev), "user_type": ut, "controller": ctrl, "sessions": int(row["size"]),
                         "reward": float(row["mean"]),
                         "share_of_optimal_savings": share_of_savings(row["mean"], unc, opt)})
    shares = pd.DataFrame(rows)
    return shares if batteries is None else shares.merge(batteries, on="ev", how="left")


def losing_evs(shares: pd.DataFrame, controller: str = "policy") -> pd.DataFrame:
    """The EVs on which ``controller`` does worse than uncontrolled charging (share < 0) or than the threshold
    rule: one row each (ev, user_type, its battery columns where known, its share, the threshold rule's, and
    ``below``: 'uncontrolled' or 'threshold'), worst first. Empty where it beats both on every EV."""
    s = shares.pivot_table(index="ev", columns="controller", values="share_of_optimal_savings", aggfunc="first")
    if controller not in s:
        return pd.DataFrame()
    info = shares.drop_duplicates("ev").set_index("ev").drop(
        columns=["controller", "sessions", "reward", "share_of_optimal_savings"])
    mine = s[controller]
    thr = s["threshold"] if "threshold" in s else pd.Series(np.nan, index=s.index)
    below = np.where(mine < 0, "uncontrolled", np.where(mine < thr, "threshold", ""))
    out = info.assign(share=mine, threshold_share=thr, below=below)
    return out[out.below != ""].sort_values("share").reset_index()


def fleet_spread(shares: pd.DataFrame) -> dict[str, dict[str, float]]:
    """{controller: {best, median, worst, evs}}: the spread of the EVs' shares (EVs without a share left out)."""
    out: dict[str, dict[str, float]] = {}
    for ctrl, block in shares.groupby("controller", sort=False):
        s = block["share_of_optimal_savings"].dropna().to_numpy()
        if s.size:
            out[str(ctrl)] = {"best": float(s.max()), "median": float(np.median(s)), "worst": float(s.min()),
                              "evs": int(s.size)}
    return out
