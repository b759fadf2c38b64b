"""The evaluation's table as ``fedcharge evaluate`` prints it (rich)."""

from __future__ import annotations

import math

from rich.console import Console
from rich.table import Table

from fedcharge import metrics as M
from fedcharge.evaluation.controllers import REFERENCE_CONTROLLERS
from fedcharge.evaluation.scoring import LEARNED, EvaluationResult, fleet_spread, losing_evs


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
    for name in LEARNED:
        for ref, by in result.policy_differences(name).items():
            console.print(f"{name} - {ref}, share of optimal savings (paired 95 % interval over the sessions): "
                          + ", ".join(f"{ut} {d:+.3f} [{lo:+.3f}, {hi:+.3f}]" for ut, (d, lo, hi) in by.items()))
    if result.fleet is not None:
        console.print("the fleet's spread, share of optimal savings per EV (best / median / worst): " + ", ".join(
            f"{c} {v['best']:.3f} / {v['median']:.3f} / {v['worst']:.3f}"
            for c, v in fleet_spread(result.fleet).items() if c not in ("uncontrolled", "optimal")))
        losing = losing_evs(result.fleet)
        if len(losing):
            console.print(f"[bold yellow]{len(losing)} EV(s) where the policy does worse than "
                          "uncontrolled charging or the threshold rule:[/]")
            for r in losing.itertuples():
                battery = (f", {r.capacity_kwh:.0f} kWh, {r.charger_kw:.1f} kW charger (a_max {r.a_max:.3f}/h)"
                           if hasattr(r, "capacity_kwh") else "")
                console.print(f"  EV {r.ev} ({r.user_type}{battery}): share {r.share:.3f}, threshold rule "
                              f"{r.threshold_share:.3f}: below {r.below}")
    for n in result.notes:
        console.print(f"[dim]{n}[/]")
