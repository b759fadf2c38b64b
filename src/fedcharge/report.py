"""``fedcharge report DIR``: one self-contained HTML page of a run (images base64-embedded).

Sections: the run (run.json), the resolved config (YAML), training curves (paper Fig. 5,
:func:`fedcharge.plots.training.plot_training_curves`, when DIR has metrics.csv), trip
distributions (Fig. 3, :func:`fedcharge.plots.trips.plot_trip_distributions`), the
evaluation table (DIR/evaluation.csv) and the one-week simulation (Fig. 6, DIR/week/).

With ``compute=True`` (the default) a missing evaluation or week simulation is computed
first (``fedcharge evaluate`` / ``simulate-week`` with their defaults); with
``compute=False`` the page says which command would fill the gap.
"""

from __future__ import annotations

import base64
import datetime
import html
import json
import tempfile
from pathlib import Path
from typing import Any

import pandas as pd

from fedcharge import metrics as M
from fedcharge.config import Config
from fedcharge.evaluation.runs import (
    build_controllers,
    evaluate_run,
    evaluation_problem,
    has_trained_policy,
    load_run_prices,
    refuse_while_training,
)
from fedcharge.evaluation.week import simulate_week, write_week
from fedcharge.plots.fleet import plot_fleet_shares
from fedcharge.plots.training import plot_learning_curve, plot_training_curves
from fedcharge.rundir import CorruptFileError, RunDir, write_text

#: the mark of a page this module wrote (``fedcharge report --out`` replaces such a page, no other file)
GENERATOR_META = '<meta name="generator" content="fedcharge report">'

CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;max-width:1250px;margin:2em auto;
     padding:0 1em;color:#222;line-height:1.45}
h1{font-size:1.6em;margin-bottom:.2em} h2{margin-top:1.8em;border-bottom:1px solid #ddd;padding-bottom:.2em}
table{border-collapse:collapse;font-size:.86em;margin:.6em 0}
th,td{border:1px solid #ccc;padding:3px 7px;text-align:right} th{background:#f3f3f3}
td:first-child,td:nth-child(2){text-align:left}
tr.sep td{border-top:2px solid #888}
img{max-width:100%;border:1px solid #eee;margin:.4em 0}
pre{background:#f7f7f7;padding:.8em;overflow:auto;font-size:.8em;max-height:32em}
.note{color:#666;font-size:.9em} .headline{font-size:1.05em;background:#eef6ee;padding:.6em;border-radius:4px}
"""

SUMMARY_COLUMNS = [
    ("controller", "controller", "{}"),
    ("user_type", "user type", "{}"),
    ("sessions", "n", "{:.0f}"),
    *((m.column, m.label, "{:.2f}") for m in M.REWARDS),
    ("cost_usd", "cost $", "{:.3f}"),
    ("energy_charged_kwh", "kWh in", "{:.1f}"),
    ("energy_discharged_kwh", "kWh out", "{:.1f}"),
    ("unmet_soc", "unmet SoC", "{:.4f}"),
    ("share_of_optimal_savings", "share of optimal savings", "{:.3f}"),
]


def _img(path: Path, alt: str) -> str:
    data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


def _fmt(v: Any, fmt: str) -> str:
    if v is None or (isinstance(v, float) and v != v):
        return "n/a"
    try:
        return fmt.format(v)
    except (ValueError, TypeError):
        return html.escape(str(v))


def summary_table_html(summary: pd.DataFrame) -> str:
    head = "".join(f"<th>{html.escape(label)}</th>" for _, label, _ in SUMMARY_COLUMNS)
    rows: list[str] = []
    types = [u for u in dict.fromkeys(summary["user_type"]) if u != "all"] + ["all"]
    for ut in types:
        first = True
        for _, r in summary[summary.user_type == ut].iterrows():
            cls = ' class="sep"' if first and rows else ""
            first = False
            cells = "".join(f"<td>{_fmt(r.get(key), fmt)}</td>" for key, _, fmt in SUMMARY_COLUMNS)
            rows.append(f"<tr{cls}>{cells}</tr>")
    return f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(rows)}</tbody></table>"


def _headline(summary: pd.DataFrame) -> str:
    learned = [c for c in dict.fromkeys(summary["controller"]) if c not in ("uncontrolled", "optimal")]
    parts = []
    for c in learned:
        s = summary[(summary.controller == c) & (summary.user_type != "all")]
        per = ", ".join(f"{r.user_type} {_fmt(r.share_of_optimal_savings, '{:.2f}')}" for r in s.itertuples())
        parts.append(f"<b>{html.escape(c)}</b>: {per} (mean {_fmt(s.share_of_optimal_savings.mean(), '{:.2f}')})")
    if not parts:
        return ""
    return ('<p class="headline">Share of the optimal savings captured, '
            "(R − R<sub>uncontrolled</sub>) / (R<sub>optimal</sub> − R<sub>uncontrolled</sub>) on evaluation "
            "days:<br>" + "<br>".join(parts) + "</p>")


def _differences_html(diffs: dict, name: str = "policy") -> str:
    """A learned controller's (``name``) share minus each planner's, per user type, with the paired 95 % interval."""
    lines = []
    for ref, by in diffs.items():
        cells = []
        for ut, (d, lo, hi) in by.items():
            if d is None:
                continue
            ci = "" if lo is None or hi is None else f" [{lo:+.3f}, {hi:+.3f}]"
            cells.append(f"{html.escape(ut)} {d:+.3f}{ci}")
        if cells:
            lines.append(f"<b>{html.escape(name)} − {html.escape(ref)}</b>: " + ", ".join(cells))
    if not lines:
        return ""
    what = "The learned policy" if name == "policy" else "The hybrid (the MPC with a learned value of SoC)"
    return (f'<p class="headline">{what} against the planner (share of optimal savings; in '
            f"brackets the paired 95 % interval over the sessions: above zero, the {html.escape(name)} is better "
            "beyond what the draw of sessions explains):<br>" + "<br>".join(lines) + "</p>")


def _fleet_spread_html(spread: dict) -> str:
    """A fleet's spread: the best, median and worst EV's share of optimal savings per controller."""
    rows = "".join(f"<tr><td>{html.escape(c)}</td><td>{v['best']:.3f}</td><td>{v['median']:.3f}</td>"
                   f"<td>{v['worst']:.3f}</td><td>{v['evs']}</td></tr>"
                   for c, v in spread.items() if c not in ("uncontrolled", "optimal"))
    if not rows:
        return ""
    return ("<h3>The fleet's spread</h3><table><thead><tr><th>controller</th><th>best EV</th><th>median EV</th>"
            f"<th>worst EV</th><th>EVs</th></tr></thead><tbody>{rows}</tbody></table>"
            '<p class="note">Share of optimal savings of each EV on its own evaluation sessions, with its own '
            "battery (DIR/fleet_evaluation.csv).</p>")


def _fleet_html(run_dir: Path, losing: list[dict]) -> str:
    """A fleet's EVs: the figure of their shares against their batteries and their spread beside the MPC's,
    and every EV the policy leaves worse off than uncontrolled charging or the threshold rule, by id."""
    with tempfile.TemporaryDirectory(prefix="fcreport-") as tmp:
        try:
            img = _img(plot_fleet_shares(run_dir, Path(tmp) / "fleet.png"), "the fleet's shares")
        except (FileNotFoundError, ValueError, KeyError) as exc:
            img = f'<p class="note">fleet figure unavailable: {html.escape(str(exc))}</p>'
    if not losing:
        flagged = '<p class="note">On every EV the policy beats uncontrolled charging and the threshold rule.</p>'
    else:
        rows = "".join(
            f"<tr><td>{r['ev']}</td><td>{html.escape(str(r['user_type']))}</td><td>{r.get('capacity_kwh', 0):.0f}</td>"
            f"<td>{r.get('charger_kw', 0):.1f}</td><td>{r.get('a_max', 0):.3f}</td><td>{r['share']:.3f}</td>"
            f"<td>{r['threshold_share']:.3f}</td><td>{html.escape(str(r['below']))}</td></tr>" for r in losing)
        flagged = (f"<h3>{len(losing)} EV(s) the policy leaves worse off</h3><table><thead><tr><th>EV</th>"
                   "<th>user type</th><th>battery, kWh</th><th>charger, kW</th><th>a_max, /h</th><th>policy</th>"
                   f"<th>threshold rule</th><th>below</th></tr></thead><tbody>{rows}</tbody></table>")
    return "<h3>The fleet EV by EV</h3>" + img + flagged


def _learning_curve_html(run_dir: Path) -> str:
    """The learning curve figure (``DIR/learning_curve.csv`` of the same evaluation), embedded."""
    with tempfile.TemporaryDirectory(prefix="fcreport-") as tmp:
        try:
            img = _img(plot_learning_curve(run_dir, Path(tmp) / "curve.png"), "learning curve")
        except (FileNotFoundError, ValueError, KeyError) as exc:
            return f'<p class="note">learning curve unavailable: {html.escape(str(exc))}</p>'
    return ("<h3>Learning curve</h3>" + img + '<p class="note">The global model after each scored round, on the '
            "same evaluation sessions; dashed: the MPC reference.</p>")


def _read_table(path: Path, columns: tuple[str, ...], notes: list[str]) -> pd.DataFrame | None:
    """The CSV table ``path`` (``None`` where it is absent, or damaged: then a note names it)."""
    if not path.is_file():
        return None
    try:
        table = pd.read_csv(path)
    except (ValueError, UnicodeDecodeError) as exc:  # pandas' ParserError / EmptyDataError are ValueErrors
        notes.append(f"{path}: not a readable CSV table ({str(exc).strip() or type(exc).__name__}): not shown")
        return None
    missing = [c for c in columns if c not in table.columns]
    if missing:
        notes.append(f"{path}: lacks the column(s) {', '.join(missing)} (damaged?): not shown")
        return None
    return table


def build_report(run_dir: Path, cfg: Config, out: Path | None = None, compute: bool = True,
                 console=None) -> Path:
    """Write ``out`` (default ``run_dir/report.html``) and return its path (a run that is being trained is
    refused: its records are not final)."""
    run_dir = Path(run_dir)
    refuse_while_training(run_dir)
    run = RunDir(run_dir)
    out = Path(out) if out is not None else run.report
    notes: list[str] = []
    sections: list[str] = []
    try:
        info = run.read_info()
    except (json.JSONDecodeError, CorruptFileError) as exc:
        info = {}
        notes.append(f"{exc}: the run's status and rounds are not shown")
    if not info and not run.info.is_file() and run.holds_run():
        notes.append(f"{run.info} is missing: the run's status and rounds are not shown")

    # -- run + config
    keys = ("mode", "agents", "fleet_size", "fraction_train", "rounds_completed", "status", "runtime_wall_s",
            "shared_metrics", "privacy")
    run_rows = "".join(
        f"<tr><td>{html.escape(k)}</td><td>{html.escape(str(info[k]))}</td></tr>"
        for k in keys if info.get(k) is not None
    )
    sections.append("<h2>Run</h2>" + (f"<table>{run_rows}</table>" if run_rows else
                                      '<p class="note">No run.json: not a training run '
                                      '(reference controllers only).</p>'))
    sections.append(f"<h2>Configuration</h2><pre>{html.escape(cfg.to_yaml())}</pre>")

    with tempfile.TemporaryDirectory(prefix="fcreport-") as tmp_name:
        tmp = Path(tmp_name)
        # -- training curves (Fig. 5)
        body = ""
        if run.metrics.is_file():
            try:
                body = _img(plot_training_curves(run_dir, tmp / "training.png"), "training curves")
            except (ImportError, FileNotFoundError, ValueError, KeyError) as exc:
                body = f'<p class="note">training curves unavailable: {html.escape(str(exc))}</p>'
                notes.append(f"training curves not shown: {exc}")
        else:
            body = '<p class="note">No metrics.csv (train with <code>fedcharge train --out DIR</code>).</p>'
            if info.get("rounds_completed"):
                notes.append(f"{run.metrics} is missing, though run.json says {info['rounds_completed']} rounds "
                             "completed: no training curves")
        sections.append("<h2>Training (Fig. 5)</h2>" + body)

        # -- trips (Fig. 3)
        from fedcharge.plots.trips import plot_trip_distributions

        sections.append("<h2>Trip distributions (Fig. 3)</h2>"
                        + _img(plot_trip_distributions(cfg, tmp / "trips.png"), "trip distributions"))

    # -- evaluation
    eval_csv = run.evaluation_csv
    problem = evaluation_problem(run_dir) if eval_csv.is_file() or run.evaluation_json.is_file() else None
    if (not eval_csv.is_file() or problem) and compute:
        if console is not None:
            console.print("report: " + (f"{problem}: evaluating again ..." if problem
                                        else "no evaluation.csv, evaluating first ..."), markup=False)
        evaluate_run(run_dir, cfg)
        problem = None
    if problem:
        notes.append(f"{problem}: the evaluation is not shown (fedcharge evaluate DIR again)")
        sections.append(f'<h2>Evaluation</h2><p class="note">{html.escape(problem)}: '
                        '<code>fedcharge evaluate DIR</code> again.</p>')
    elif (summary := _read_table(eval_csv, ("user_type", "zero_gap_sessions"), notes)) is not None:
        extra = ""
        if run.evaluation_json.is_file():
            ej = json.loads(run.evaluation_json.read_text())
            extra = "".join(_differences_html(ej.get(f"{c}_minus_reference") or {}, c) for c in ("policy", "hybrid"))
            extra += "".join(f'<p class="note">{html.escape(n)}</p>' for n in ej.get("notes", []))
            extra += _fleet_spread_html(ej.get("fleet_spread") or {})
            if ej.get("fleet_spread"):
                extra += _fleet_html(run_dir, ej.get("losing_evs") or [])
        if run.learning_curve.is_file():
            extra += _learning_curve_html(run_dir)
        zero = summary.drop_duplicates("user_type")[["user_type", "zero_gap_sessions"]]
        zero_txt = ", ".join(f"{r.user_type}: {r.zero_gap_sessions}" for r in zero.itertuples())
        sections.append(
            "<h2>Evaluation (evaluation days, fixed sessions)</h2>" + _headline(summary)
            + summary_table_html(summary)
            + f'<p class="note">Rewards are per session (mean); cost $ = Σ price × energy (negative: net '
              f"revenue). Sessions where optimal == uncontrolled: {html.escape(zero_txt)}.</p>" + extra
        )
    else:
        sections.append('<h2>Evaluation</h2>'
                        '<p class="note">Not evaluated yet: <code>fedcharge evaluate DIR</code>.</p>')

    # -- week
    week = run.week
    have_week = (week / "week.png").is_file()
    stale_week = have_week and not run.is_current(run.recorded_source(run.week_source))
    if (not have_week or stale_week) and compute:
        if console is not None:
            console.print("report: " + ("the week simulation is older than the run's checkpoints, simulating again ..."
                                        if stale_week else "no week simulation, simulating first ..."))
        main = "policy" if has_trained_policy(run_dir) else "mpc"
        source = run.policy_source()
        prices = load_run_prices(cfg)
        names = list(dict.fromkeys([main, "uncontrolled", "optimal"]))
        res = simulate_week(cfg, prices, build_controllers(names, cfg, prices, run_dir))
        write_week(res, week, cfg.battery.capacity_kwh, main_controller=main, source=source)
        stale_week = False
    if stale_week:
        sections.append('<h2>One week</h2><p class="note">week/ was simulated with older checkpoints than the run '
                        'holds now: <code>fedcharge simulate-week DIR</code> again.</p>')
    elif (week / "week.png").is_file():
        body = _img(week / "week.png", "one week")
        costs = _read_table(week / "costs.csv", ("ev", "user_type", "controller", "cost_usd"), notes)
        if costs is not None:
            t = costs.pivot_table(index=["ev", "user_type"], columns="controller", values="cost_usd", sort=False)
            head = "".join(f"<th>{html.escape(str(c))} $</th>" for c in t.columns)
            rows = "".join(
                f"<tr><td>EV {ev + 1}</td><td>{html.escape(ut)}</td>"
                + "".join(f"<td>{v:.2f}</td>" for v in r.to_numpy()) + "</tr>"
                for (ev, ut), r in t.iterrows()
            )
            body = (f"<table><thead><tr><th>EV</th><th>user type</th>{head}</tr></thead><tbody>{rows}</tbody>"
                    "</table><p class=\"note\">Week cost per EV ($, negative = net revenue).</p>" + body)
        for p in sorted(week.glob("ev*_*.png")):
            body += _img(p, p.stem)
        sections.append("<h2>One week on evaluation prices (Fig. 6)</h2>" + body)
    else:
        sections.append('<h2>One week</h2>'
                        '<p class="note">Not simulated yet: <code>fedcharge simulate-week DIR</code>.</p>')

    if console is not None:
        for n in notes:
            console.print(f"report: {n}", markup=False)
    now = datetime.datetime.now().strftime("%Y-%m-%d %H:%M")
    title = f"fedcharge report: {run_dir.name}"
    page = (
        f"<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\">{GENERATOR_META}"
        f"<title>{html.escape(title)}</title>"
        f"<style>{CSS}</style></head><body><h1>{html.escape(title)}</h1>"
        f'<p class="note">{html.escape(str(run_dir.resolve()))} — generated {now}</p>'
        + "".join(sections)
        + "".join(f'<p class="note">{html.escape(n)}</p>' for n in notes)
        + "</body></html>"
    )
    return write_text(out, page)
