"""Score controllers on the run's evaluation sessions (docs/model.md §8).

Every controller plays every evaluation session through :class:`EVChargingEnv` (the
environment computes reward, projection and bills; nothing is re-implemented here).
Per session: reward and its three parts, cost in $ (sum of price x energy, negative =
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
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd
from rich.console import Console
from rich.table import Table

from fedcharge import metrics as M
from fedcharge.config import Config
from fedcharge.env.ev_env import EVChargingEnv
from fedcharge.env.factory import state_price_inputs
from fedcharge.evaluation.sessions import evaluation_sessions
from fedcharge.session import Session
from fedcharge.evaluation.controllers import (
    REFERENCE_CONTROLLERS,
    PolicyController,
    StepContext,
    make_reference_controller,
)
from fedcharge.run import RunDir, atomic_write, write_json

ZERO_GAP = 1e-9
METRICS = (
    *(m.key for m in M.REWARDS),
    "cost_usd",
    "energy_charged_kwh",
    "energy_discharged_kwh",
    "unmet_soc",
    "soc_final",
)


class _NoSampler:
    """The evaluation env only plays given sessions."""

    prices = None

    def sample(self, rng):  # pragma: no cover - guard
        raise RuntimeError("the evaluation environment plays given sessions only")


def evaluation_env(cfg: Config, prices) -> EVChargingEnv:
    """A single EVChargingEnv with the training-set observation scaling of ``prices``."""

    return EVChargingEnv(cfg, _NoSampler(), **state_price_inputs(cfg, prices))


def play_session(controller, env: EVChargingEnv, session: Session, trace: bool = False) -> dict[str, Any]:
    """Play one session; returns its metrics (and with ``trace`` the hourly steps)."""
    obs, _ = env.reset(options={"session": session})
    controller.begin(session)
    soc = float(session.soc_arrival)
    out: dict[str, Any] = dict.fromkeys(METRICS, 0.0)
    steps = []
    for k in range(session.duration_h):
        a = controller.act(obs, StepContext(session, k, soc))
        obs, r, terminated, _, info = env.step(np.array([a], dtype=np.float64))
        out[M.REWARD.key] += r
        for part in M.REWARD_PARTS:
            out[part.key] += info[part.key]
        out["cost_usd"] += info["cost_usd"]
        e = info["energy_kwh"]
        if e > 0:
            out["energy_charged_kwh"] += e
        else:
            out["energy_discharged_kwh"] -= e
        if trace:
            steps.append(
                {
                    "k": k,
                    "hour": info["hour"],
                    "soc": soc,
                    "soc_end": info["soc"],
                    "action": info["action_applied"],
                    "price_usd_per_mwh": info["price_usd_per_mwh"],
                    "energy_kwh": e,
                    "cost_usd": info["cost_usd"],
                    "reward": r,
                }
            )
        soc = float(info["soc"])
    out["soc_final"] = soc
    out["unmet_soc"] = max(float(session.soc_departure) - soc, 0.0)
    if trace:
        out["trace"] = steps
    return out


def run_controller(controller, sessions: Mapping[str, Sequence[Session]], env: EVChargingEnv) -> pd.DataFrame:
    """One row per session: controller, user_type, session (index), duration_h, METRICS."""
    rows = []
    for user_type, ss in sessions.items():
        for i, s in enumerate(ss):
            m = play_session(controller, env, s)
            rows.append({"controller": controller.name, "user_type": user_type, "session": i,
                         "duration_h": s.duration_h, **m})
    return pd.DataFrame(rows)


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
    #: the global model's share by round (:func:`learning_curve`), where the evaluation computed it
    curve: pd.DataFrame | None = None
    #: each EV's share per controller (:func:`fedcharge.evaluation.fleet.ev_shares`), a fleet's evaluation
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

    def policy_differences(self) -> dict[str, dict[str, tuple[float, float, float]]]:
        """share(policy) - share(reference), with its paired 95 % interval, per user type (``all``
        pooled), for each planner reference evaluated beside a ``policy``: ``{"mpc": {ut: (d, lo, hi)}}``."""
        names = set(self.summary["controller"])
        if "policy" not in names:
            return {}
        types = list(dict.fromkeys(self.summary["user_type"]))
        return {ref: {ut: self.share_difference_interval("policy", ref, ut) for ut in types}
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
            "policy_minus_reference": {ref: {u: [clean(v) for v in d] for u, d in by.items()}
                                       for ref, by in self.policy_differences().items()},
            "seconds": self.seconds,
            "notes": self.notes,
        } | ({} if self.fleet is None else {"fleet_spread": _fleet_spread(self.fleet)})


def _fleet_spread(shares: pd.DataFrame) -> dict[str, dict[str, float]]:
    from fedcharge.evaluation.fleet import fleet_spread  # the fleet module imports this one

    return fleet_spread(shares)


def evaluate_controllers(
    cfg: Config,
    prices,
    sessions: Mapping[str, Sequence[Session]],
    controllers: Sequence[Any],
) -> EvaluationResult:
    """Play every controller on every session; ``uncontrolled`` and ``optimal`` are added if missing."""
    env = evaluation_env(cfg, prices)
    ctrls = list(controllers)
    names = [c.name for c in ctrls]
    if len(set(names)) != len(names):
        raise ValueError(f"controller names must be unique, got {names}")
    for needed in ("optimal", "uncontrolled"):
        if needed not in names:
            ctrls.insert(0, make_reference_controller(needed, cfg, prices))
    order = {n: i for i, n in enumerate(["uncontrolled", "threshold", "mpc", "optimal"])}
    ctrls.sort(key=lambda c: order.get(c.name, 10))
    frames, seconds = [], {}
    for c in ctrls:
        t0 = time.perf_counter()
        frames.append(run_controller(c, sessions, env))
        seconds[c.name] = time.perf_counter() - t0
    per_session = pd.concat(frames, ignore_index=True)
    result = EvaluationResult(summarize(per_session), per_session, seconds)
    # sanity: the perfect-foresight optimum bounds every controller on every session
    key = ["user_type", "session"]
    opt = per_session[per_session.controller == "optimal"].set_index(key)["reward"]
    for c in ctrls:
        if c.name == "optimal":
            continue
        r = per_session[per_session.controller == c.name].set_index(key)["reward"]
        worst = float((r - opt).max())
        if worst > 1e-6:  # pragma: no cover - would be a bug in the LP or the environment
            result.notes.append(f"WARNING: {c.name} beats the optimum by {worst:.3g} on some session")
    n = sum(len(v) for v in sessions.values())
    for c in ctrls:
        if getattr(c, "solves", 0):
            result.notes.append(
                f"{c.name}: {c.solves} LP solves, {1e3 * c.solve_time_s / c.solves:.3f} ms per solve (HiGHS)"
            )
    result.notes.append(f"{n} sessions ({', '.join(f'{k}: {len(v)}' for k, v in sessions.items())})")
    return result


# --------------------------------------------------------------------------- runs
def load_run_prices(cfg: Config):
    """The run's price data (``fedcharge.prices.load_prices``)."""
    from fedcharge.prices import load_prices  # provided by the prices package

    return load_prices(cfg.prices)


def has_trained_policy(run_dir: Path) -> bool:
    """Whether ``run_dir`` holds a trained policy (checkpoints of ``fedcharge train``)."""
    return RunDir(run_dir).has_policy()


def load_run_policy(run_dir: Path, cfg: Config, name: str = "policy") -> PolicyController:
    """The trained controller of a run: the global model (federated, centralized), or each
    agent's own model for its user type (local-only runs, or where no global model exists).

    The networks are built from the run's checkpoints alone (:meth:`RunDir.load_policy`)."""
    run = RunDir(run_dir)
    info = run.read_info()
    mode = info.get("mode", cfg.federation.mode)
    agents = info.get("agents", cfg.federation.agents)
    agents = [a if isinstance(a, str) else a.get("user_type", a.get("name")) for a in agents]
    if mode != "local" and run.weights_path("global").is_file():
        return PolicyController(run.load_policy("global"), name=name)
    per_type: dict[str, Any] = {}
    for i, ut in enumerate(agents):
        if ut not in per_type and run.weights_path(i).is_file():
            per_type[ut] = run.load_policy(i)
    if not per_type:
        raise FileNotFoundError(f"{run_dir}: no checkpoints (checkpoints/global_latest.npz or agent_<i>_latest.npz)")
    return PolicyController(per_type, name=name)


def build_controllers(names: Sequence[str], cfg: Config, prices: Any, run_dir: Path | None) -> list[Any]:
    """The controllers named ``names`` (``policy``: the run's trained policy, see :func:`load_run_policy`)."""
    out = []
    for n in names:
        if n == "policy":
            if run_dir is None or not has_trained_policy(run_dir):
                raise FileNotFoundError(
                    f"controller 'policy' needs a trained run (checkpoints/ in {run_dir}); "
                    f"train with `fedcharge train --out DIR` or pick from {', '.join(REFERENCE_CONTROLLERS)}"
                )
            out.append(load_run_policy(run_dir, cfg))
        else:
            out.append(make_reference_controller(n, cfg, prices))
    return out


def default_controllers(run_dir: Path | None) -> list[str]:
    """The reference controllers, plus ``policy`` where ``run_dir`` holds checkpoints."""
    names = list(REFERENCE_CONTROLLERS)
    if run_dir is not None and has_trained_policy(run_dir):
        names.append("policy")
    return names


def evaluate_run(
    run_dir: Path,
    cfg: Config,
    controllers: Sequence[str] | None = None,
    prices=None,
    write: bool = True,
    curve: bool = True,
) -> EvaluationResult:
    """Evaluate ``controllers`` (default: the reference ones, plus ``policy`` if the run has
    checkpoints) on the run's evaluation sessions; write evaluation.csv/.json (and the
    per-session CSV) into ``run_dir``. With ``policy`` and ``curve``, also the global model's
    learning curve on the same sessions (:func:`learning_curve`, at :func:`curve_rounds`):
    ``result.curve``, DIR/learning_curve.csv."""

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    if prices is None:
        prices = load_run_prices(cfg)
    names = list(controllers) if controllers else default_controllers(run_dir)
    source = RunDir(run_dir).policy_source()  # before loading: what this evaluation is of
    if cfg.fleet.varies:  # no two EVs alike: each on its own sessions and battery
        from fedcharge.evaluation.fleet import fleet_evaluation  # the fleet module imports this one

        result = fleet_evaluation(cfg, prices, run_dir, names)
        if write:
            write_result(result, run_dir, source)
        return result
    sessions = evaluation_sessions(cfg, prices, run_dir)
    ctrls = build_controllers(names, cfg, prices, run_dir)
    result = evaluate_controllers(cfg, prices, sessions, ctrls)
    rounds = curve_rounds(run_dir, cfg) if "policy" in names and curve else []
    if rounds:
        result.curve = learning_curve(cfg, prices, sessions, result, run_dir, rounds)
    if write:
        write_result(result, run_dir, source)
    return result


def curve_rounds(run_dir: Path, cfg: Config) -> list[int]:
    """The rounds the learning curve scores: every ``federation.eval_every``-th (10 where it is 0) and
    the last, where the run kept that round's global checkpoint; none for a ``local`` run (its agents
    are never averaged: there is no global model to follow)."""
    run = RunDir(run_dir)
    info = run.read_info() if run.info.is_file() else {}
    if info.get("mode", cfg.federation.mode) == "local":
        return []
    saved = run.global_rounds()
    if not saved:
        return []
    every = cfg.federation.eval_every or 10
    last = saved[-1]
    return [r for r in saved if r > 0 and (r % every == 0 or r == last)]


def learning_curve(cfg: Config, prices, sessions: Mapping[str, Sequence[Session]], result: "EvaluationResult",
                   run_dir: Path, rounds: Sequence[int]) -> pd.DataFrame:
    """The global model's share of optimal savings after each of ``rounds``, per user type and pooled
    (``all``), on the evaluation's own sessions against its ``uncontrolled`` and ``optimal`` rewards.

    Columns: round, user_type, sessions, reward, share_of_optimal_savings (one row per round and type)."""
    run = RunDir(run_dir)
    env = evaluation_env(cfg, prices)
    refs = result.per_session[result.per_session.controller.isin(["uncontrolled", "optimal"])]
    frames = []
    for r in rounds:
        policy = PolicyController(run.load_policy("global", round=r), name="policy")
        per = pd.concat([refs, run_controller(policy, sessions, env)], ignore_index=True)
        s = summarize(per)
        s = s[s.controller == "policy"][["user_type", "sessions", "reward", "share_of_optimal_savings"]]
        frames.append(s.assign(round=int(r)))
    cols = ["round", "user_type", "sessions", "reward", "share_of_optimal_savings"]
    return pd.concat(frames, ignore_index=True)[cols] if frames else pd.DataFrame(columns=cols)


def evaluation_is_current(run_dir: Path) -> bool:
    """Whether DIR/evaluation.json was computed from the run's current checkpoints (``policy_source``)."""
    run = RunDir(run_dir)
    return run.is_current(run.recorded_source(run.evaluation_json, "policy_source"))


def write_result(result: EvaluationResult, run_dir: Path, source: dict[str, Any] | None = None) -> list[Path]:
    """Atomically write evaluation.csv, evaluation.json (with ``source``: the checkpoints it evaluated,
    :meth:`RunDir.policy_source`) and evaluation_sessions.csv into ``run_dir``."""
    run = RunDir(run_dir)
    data = result.to_json() | {"policy_source": run.policy_source() if source is None else source}
    written = [
        atomic_write(run.evaluation_csv, lambda p: result.summary.to_csv(p, index=False, float_format="%.6g")),
        write_json(run.evaluation_json, data),
        atomic_write(run.evaluation_sessions,
                     lambda p: result.per_session.to_csv(p, index=False, float_format="%.8g")),
    ]
    if result.fleet is not None:
        fleet = result.fleet
        written.append(atomic_write(run.fleet_evaluation, lambda p: fleet.to_csv(p, index=False, float_format="%.6g")))
    else:
        run.fleet_evaluation.unlink(missing_ok=True)
    curve = result.curve
    if curve is not None:  # learning_curve.csv belongs to this evaluation, an older one goes
        written.append(atomic_write(run.learning_curve, lambda p: curve.to_csv(p, index=False, float_format="%.6g")))
    else:
        run.learning_curve.unlink(missing_ok=True)
    return written


def print_table(result: EvaluationResult, console=None, title: str = "Evaluation") -> None:
    """Rich table of the summary."""

    console = console or Console()
    if not console.is_terminal and console.width < 140:  # pipes/CI: do not squeeze the table
        console = Console(width=140)
    t = Table(title=title)
    cols = [
        ("controller", "controller", None),
        ("user_type", "user type", None),
        ("sessions", "n", "{:d}"),
        (M.REWARD.key, "reward", "{:.2f}"),
        # a part that is 0 for every controller (wear, where the config has none) is left out
        *((part.key, part.label.removesuffix(" part"), "{:.2f}") for part in M.REWARD_PARTS
          if part.key in result.summary and bool((result.summary[part.key] != 0).any())),
        ("cost_usd", "cost $", "{:.3f}"),
        ("energy_charged_kwh", "kWh in", "{:.1f}"),
        ("energy_discharged_kwh", "kWh out", "{:.1f}"),
        ("unmet_soc", "unmet SoC", "{:.4f}"),
        ("share_of_optimal_savings", "share of opt. savings", "{:.3f}"),
    ]
    for _, label, _ in cols:
        t.add_column(label, justify="left" if label in ("controller", "user type") else "right")
    sm = result.summary
    types = [u for u in dict.fromkeys(sm["user_type"]) if u != "all"] + ["all"]
    for i, ut in enumerate(types):
        if i:
            t.add_section()
        for _, row in sm[sm.user_type == ut].iterrows():
            cells = []
            for key, _, fmt in cols:
                v = row[key]
                if fmt is None:
                    cells.append(str(v))
                elif isinstance(v, float) and not math.isfinite(v):
                    cells.append("n/a")
                else:
                    cells.append(fmt.format(int(v) if fmt == "{:d}" else v))
            style = "bold" if row["controller"] not in REFERENCE_CONTROLLERS else None
            t.add_row(*cells, style=style)
    console.print(t)
    zero = result.summary.drop_duplicates("user_type")[["user_type", "zero_gap_sessions"]]
    z = {r.user_type: int(r.zero_gap_sessions) for r in zero.itertuples()}
    console.print(f"sessions where optimal == uncontrolled (share undefined for them alone): {z}")
    for ref, by in result.policy_differences().items():
        console.print(f"policy - {ref}, share of optimal savings (paired 95 % interval over the sessions): " + ", ".join(
            f"{ut} {d:+.3f} [{lo:+.3f}, {hi:+.3f}]" for ut, (d, lo, hi) in by.items()))
    if result.fleet is not None:
        console.print("the fleet's spread, share of optimal savings per EV (best / median / worst): " + ", ".join(
            f"{c} {v['best']:.3f} / {v['median']:.3f} / {v['worst']:.3f}"
            for c, v in _fleet_spread(result.fleet).items() if c not in ("uncontrolled", "optimal")))
    for n in result.notes:
        console.print(f"[dim]{n}[/]")
