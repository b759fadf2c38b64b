"""The ``fedcharge`` command line (typer + rich).

Each command is thin: it loads the validated config and calls the library.
Heavy imports (jax, flwr) happen inside the commands that need them.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
from pathlib import Path
from typing import NoReturn, Optional

import typer
from rich.markup import escape

import fedcharge.cli.common as common
import fedcharge.cli.serve as serve_cli
from fedcharge.cli.common import Commands, ConfigOpt, OverwriteOpt, console, fail, load, output, run_config
from fedcharge.cli.config import app as config_app
from fedcharge.cli.plot import app as plot_app
from fedcharge.cli.prices import app as prices_app
from fedcharge.config import Config, ConfigError, config_from_dict
from fedcharge.launch.supervisor import RunInterrupted
from fedcharge.prices.errors import PriceDataError
from fedcharge.rundir import RunDir

app = typer.Typer(
    name="fedcharge",
    help="Federated SAC for real-time EV charging / V2G control (Flower + PyTorch).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    cls=Commands,
)
app.add_typer(prices_app, name="prices")
app.add_typer(plot_app, name="plot")
app.add_typer(config_app, name="config")
app.command("serve")(serve_cli.serve)
app.command("charge-point")(serve_cli.charge_point)
app.command("hash-password")(serve_cli.hash_password)

@app.callback()
def _options(debug: bool = typer.Option(False, "--debug", help="show the traceback of an error")) -> None:
    """Federated SAC for real-time EV charging / V2G control (Flower + PyTorch)."""
    common.DEBUG = debug


@app.command()
def demo(
    config: Optional[Path] = ConfigOpt,
    controller: str = typer.Option("threshold", help="uncontrolled | threshold | mpc"),
    seed: int = typer.Option(0, min=0, help="seed of the week's itineraries"),
) -> None:
    """Play one evaluation week per user type with a simple controller; print the week's costs."""
    # the evaluation stack (HiGHS, the controllers) loads only for the commands that use it
    from fedcharge.demo import run_demo

    cfg = load(config)
    try:
        run_demo(cfg, controller=controller, seed=seed, console=console)
    except (ValueError, ConfigError) as exc:
        fail(str(exc))


@app.command()
def train(
    config: Optional[Path] = ConfigOpt,
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="run directory (metrics, checkpoints, TensorBoard)"),
    rounds: Optional[int] = typer.Option(None, "--rounds", "-r", help="federated rounds (default: the config's)"),
    mode: Optional[str] = typer.Option(None, "--mode", "-m", help="federated | local | centralized"),
    resume: Optional[Path] = typer.Option(
        None, "--resume", help="run directory to continue from its last completed round (its config.yaml is used)"
    ),
    runtime: str = typer.Option("simulation", help="simulation (in-process) | superlink (flwr run, local SuperLink)"),
    overwrite: bool = typer.Option(False, "--overwrite",
                                   help="replace the run already in --out (removes all its files)"),
    pretrain_only: bool = typer.Option(
        False, "--pretrain-only", help="train only the run's pretraining (DIR/pretrain, simulated EVs) and stop: the "
        "fleet rounds then run on the deployment runtime (flwr run ... out-dir=DIR)"),
    verbose: bool = typer.Option(False, "--verbose", "-v", help="show Flower's log"),
) -> None:
    """Train the EV agents with federated SAC on Flower's simulation runtime (paper Algorithm 1)."""
    # Flower, Ray and JAX load only for training
    from fedcharge.federation.run_settings import FederationError
    from fedcharge.launch.training import train as run_training

    if resume is not None:
        if out is not None and out.resolve() != resume.resolve():
            fail("--resume DIR continues DIR: leave out --out or give the same directory")
        out = resume
        run_cfg = RunDir(out).config
        if not run_cfg.is_file():
            fail(f"--resume: {run_cfg} not found (no earlier run in {out})")
        cfg = load(run_cfg)
        if mode is not None and mode != cfg.federation.mode:
            fail(f"--resume: the run in {out} is mode {cfg.federation.mode!r}; --mode cannot change it")
    elif out is None:
        fail("give --out DIR (a new run) or --resume DIR (continue one)")
    else:
        cfg = load(config)
    if rounds is not None or mode is not None:
        data = cfg.model_dump(mode="json")
        if rounds is not None:
            data["federation"]["num_rounds"] = rounds
        if mode is not None:
            data["federation"]["mode"] = mode
        try:
            cfg = config_from_dict(data, "--rounds/--mode")
        except ConfigError as exc:
            fail(str(exc))
    if not verbose:  # Flower's INFO lines (and its run_simulation notice) would break the progress bar
        os.environ.setdefault("FLWR_LOG_LEVEL", "ERROR")
        logging.getLogger("flwr").setLevel(logging.ERROR)
    source = ("the default set-up" if resume is None and config is None
              else escape(str(RunDir(out).config if resume is not None else config)))
    fed = cfg.federation
    if cfg.fleet.size is None and not cfg.fleet.varies:
        who = f"agents {fed.agents}"
    else:  # a fleet: its size and types, not a list of N names
        who = (f"a fleet of {cfg.fleet_size} EVs ({', '.join(dict.fromkeys(fed.agents))}"
               + (", each with its own habits and battery" if cfg.fleet.varies else "") + ")")
    sampled = (f", each EV with probability {fed.fraction_train:.0%} a round" if fed.sampling == "poisson"
               else f", {fed.fraction_train:.0%} sampled a round")
    extra = (sampled if fed.fraction_train < 1 else "") + (_dp_line(cfg) if fed.dp.enabled else "") + (
        ", SecAgg+" if fed.secagg.enabled else "")
    from fedcharge.launch.runtime import ray_cluster  # fedcharge only: flwr, ray and jax load where they run

    cluster = ray_cluster(cfg)
    if cluster and runtime == "simulation":
        extra += f", clients on the Ray cluster at {escape(cluster)}"
    if overwrite and resume is not None:
        fail("--resume continues the run in DIR; --overwrite would remove it: give one of them")
    if pretrain_only:
        if resume is not None or cfg.pretrain.rounds == 0:
            fail("--pretrain-only: " + ("give a new run's --out, not --resume" if resume is not None
                                         else f"{source} has no pretraining (pretrain.rounds = 0)"))
        n_pre = cfg.pretrain.rounds
        console.print(f"fedcharge train: {source}, its pretraining only: {n_pre} round{'s' * (n_pre != 1)} on "
                      f"{cfg.pretrain.evs} simulated EVs -> {RunDir(out).pretrain}")
    else:
        console.print(f"fedcharge train: {source}, mode [bold]{fed.mode}[/], {who}{extra}, "
                      f"{fed.num_rounds} rounds -> {out}")
    if fed.dp.enabled and not pretrain_only:
        from fedcharge.federation.privacy import noise_warnings  # flwr: only a DP run needs it

        for line in noise_warnings(cfg):
            console.print(f"[yellow]warning:[/] {escape(line)}", soft_wrap=True)
    try:
        info = run_training(cfg, out, resume=resume is not None, runtime=runtime, progress=True, console=console,
                            overwrite=overwrite, pretrain_only=pretrain_only)
    except (FederationError, ConfigError, ValueError) as exc:
        fail(str(exc))
    except KeyboardInterrupt as exc:
        _interrupted(out, exc)
    where, asked = (RunDir(out).pretrain, cfg.pretrain.rounds) if pretrain_only else (out, cfg.federation.num_rounds)
    if info.get("nothing_to_do"):
        console.print(f"nothing to do: the run in {escape(str(where))} has completed {info['rounds_completed']} rounds "
                      f"and {asked} are asked for; its files are unchanged", soft_wrap=True)
        return
    fails = info.get("failures_count", 0)
    spent = (info.get("privacy") or {}).get("spent")
    console.print(
        f"done: {info['rounds_completed']} rounds in {info['runtime_wall_s']:.1f} s"
        + (f", [yellow]{fails} client failures[/]" if fails else "")
        + (f", last eval mean reward {info['last_eval']['mean_reward']:.2f}" if info.get("last_eval") else "")
        + (f", privacy spent: epsilon {spent['epsilon']:.2f} at delta {spent['delta']:g}" if spent else "")
    )
    if info.get("error") and info.get("status") == "completed":  # a planned early end (the privacy budget)
        console.print(f"[yellow]{escape(str(info['error']))}[/]")
    if pretrain_only:
        console.print("the fleet rounds start from it: flwr run ... --run-config "
                      f"'config-path=\"{escape(str(config))}\" out-dir=\"{escape(str(out))}\"' (docs/deployment.md §7)",
                      soft_wrap=True)


def _dp_line(cfg: Config) -> str:
    """The DP settings and the epsilon the whole run will spend (the accountant of its sampling)."""
    from fedcharge.federation.privacy import epsilon_after  # flwr and dp-accounting: only a DP run needs them

    dp, rounds = cfg.federation.dp, cfg.federation.num_rounds
    credit = "Poisson-sampled" if cfg.federation.sampling == "poisson" else "no credit for the sampling"
    return (f", DP (noise {dp.noise_multiplier:g}, clipping {dp.clipping_norm:g}; epsilon "
            f"{epsilon_after(cfg, rounds):.2f} at delta {dp.delta:g} after {rounds} rounds, {credit})")


def _interrupted(out: Path, exc: KeyboardInterrupt) -> NoReturn:
    """One line after SIGINT / SIGTERM, then exit 130 / 143 (without waiting for Flower's threads)."""
    sig = exc.signame if isinstance(exc, RunInterrupted) else "SIGINT"
    code = exc.exit_code if isinstance(exc, RunInterrupted) else 130
    try:
        done = RunDir(out).read_info().get("rounds_completed", "?")
    except (OSError, ValueError):
        done = "?"
    console.print(f"[yellow]interrupted[/] ({sig}) after round {done}; continue with: fedcharge train --resume "
                  f"{escape(str(out))}",
                  soft_wrap=True)
    if any(t.is_alive() and not t.daemon for t in threading.enumerate() if t is not threading.main_thread()):
        # Flower's worker threads may still wait on Ray: the run is recorded and every child ended
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    raise typer.Exit(code=code)


# --------------------------------------------------------------------------- evaluation
ControllersOpt = typer.Option(
    None,
    "--controllers",
    help="comma-separated: uncontrolled,threshold,mpc,smpc,optimal,policy,hybrid "
    "(default: the four reference controllers, plus policy when DIR holds checkpoints, and hybrid when they hold "
    "its network)",
)


@app.command()
def evaluate(
    run_dir: Path = typer.Argument(...,
                                   help="run directory of `fedcharge train`, or any folder (reference controllers)"),
    controllers: Optional[str] = ControllersOpt,
    config: Optional[Path] = ConfigOpt,
    round: Optional[int] = typer.Option(
        None, "--round", min=0, help="score the global model of this round (default: the last completed, "
        "the one run.json names; a run still training needs it)"),
) -> None:
    """Score controllers on the run's fixed evaluation sessions: table + DIR/evaluation.csv/.json."""
    # the evaluation stack (HiGHS, the controllers, JAX for a policy) loads only for the commands that use it
    from fedcharge.evaluation.runs import evaluate_run
    from fedcharge.evaluation.sessions import EvaluationSessionsError
    from fedcharge.evaluation.tables import print_table

    cfg = run_config(run_dir, config)
    names = [n.strip() for n in controllers.split(",") if n.strip()] if controllers is not None else None
    if names == []:
        fail(f"--controllers {controllers!r} names no controller")
    try:
        result = evaluate_run(run_dir, cfg, names, round=round)
    except (EvaluationSessionsError, FileNotFoundError, PriceDataError, ConfigError, ValueError) as exc:
        fail(str(exc))
    which = "" if round is None else f", the global model of round {round}"
    print_table(result, console, title=f"Evaluation of {escape(str(run_dir))} (evaluation days{which})")
    run = RunDir(run_dir)
    console.print(f"wrote {run.evaluation_csv}, {run.evaluation_json}")
    if result.curve is not None:
        pooled = result.curve[result.curve.user_type == "all"]
        console.print("learning curve of the global model, share of optimal savings (all types) by round: "
                      + ", ".join(f"{r} {v:.3f}" for r, v in zip(pooled["round"], pooled["share_of_optimal_savings"]))
                      + f"; wrote {run.learning_curve}")


@app.command("simulate-week")
def simulate_week_cmd(
    run_dir: Path = typer.Argument(..., help="run directory of `fedcharge train`, or any folder"),
    controller: Optional[str] = typer.Option(
        None, "--controller", help="controller in control (default: policy if DIR holds checkpoints, else mpc)"
    ),
    config: Optional[Path] = ConfigOpt,
) -> None:
    """Paper Fig. 6: one week of trips of each EV on evaluation prices -> DIR/week/ (trace, costs, PNGs)."""
    # the evaluation stack and matplotlib load only for the commands that use them
    from fedcharge.evaluation.runs import build_controllers, has_trained_policy, load_run_prices, refuse_while_training
    from fedcharge.evaluation.week import print_week, simulate_week, write_week

    cfg = run_config(run_dir, config)
    main = controller or ("policy" if has_trained_policy(run_dir) else "mpc")
    names = list(dict.fromkeys([main, "uncontrolled", "optimal"]))
    try:
        if "policy" in names or "hybrid" in names:
            refuse_while_training(run_dir)
        source = RunDir(run_dir).policy_source()  # the checkpoints this week is simulated with
        prices = load_run_prices(cfg)
        result = simulate_week(cfg, prices, build_controllers(names, cfg, prices, run_dir))
        paths = write_week(result, RunDir(run_dir).week, cfg.battery.capacity_kwh, main_controller=main, source=source)
    except (FileNotFoundError, PriceDataError, ConfigError, ValueError) as exc:
        fail(str(exc))
    print_week(result, console)
    console.print(f"wrote {', '.join(str(p) for p in paths)}")


@app.command()
def report(
    run_dir: Path = typer.Argument(..., help="run directory of `fedcharge train`, or any folder"),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="HTML to write (default: RUN_DIR/report.html)"),
    compute: bool = typer.Option(
        True, "--compute/--no-compute", help="evaluate / simulate the week first where DIR lacks them"
    ),
    config: Optional[Path] = ConfigOpt,
    overwrite: bool = OverwriteOpt,
) -> None:
    """One self-contained HTML page: config, training curves, trips, evaluation table, the week."""
    # the report loads the evaluation stack and matplotlib only for this command
    from fedcharge.evaluation.sessions import EvaluationSessionsError
    from fedcharge.report import GENERATOR_META, build_report
    from fedcharge.rundir.outputs import starts_with

    own = RunDir(run_dir).report
    out = output(out if out is not None else own, "HTML report", [run_dir, *([config] if config else [])],
                 owned=[own], is_own=starts_with(GENERATOR_META.encode()), overwrite=overwrite)
    cfg = run_config(run_dir, config)
    try:
        path = build_report(run_dir, cfg, out, compute=compute, console=console)
    except (EvaluationSessionsError, FileNotFoundError, PriceDataError, ConfigError, ValueError) as exc:
        fail(str(exc))
    console.print(f"wrote {path}")


def main() -> None:
    app()


if __name__ == "__main__":
    main()
