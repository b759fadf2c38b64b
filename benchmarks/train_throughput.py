"""Training throughput figures of fedcharge. Prints figures; not a test.

    python benchmarks/train_throughput.py                   # everything
    python benchmarks/train_throughput.py --only learner    # agent-updates/s: SACAgent vs SB3 and SBX SAC
    python benchmarks/train_throughput.py --only learner --threads 1 --updates 500 --repeats 3 --alternations 3
    python benchmarks/train_throughput.py --only federation # Flower overhead per round + paper run wall time
    python benchmarks/train_throughput.py --only federation --rounds 20   # a shorter run
    python benchmarks/train_throughput.py --only federation --rounds 0 --scale-rounds 30  # agent rows only

Learner part: agent-updates/s (one update = one SAC gradient step on a batch of 128) of
``fedcharge.learner.SACAgent``, of ``stable_baselines3.SAC`` (PyTorch) and of ``sbx.SAC`` (SBX, the
JAX port of Stable-Baselines3) with the same networks (actor 4x128, critics 3x128, ReLU), batch,
gamma, tau and automatic entropy (configs/paper.yaml's SAC: the plain critic Q(s, a), MSE, no
observation transform), timed on gradient steps only over a replay buffer pre-filled with random
transitions (SB3 and SBX: ``model.train(gradient_steps=N, batch_size=128)``; fedcharge:
``agent.update(N)``, one compiled call). Every measurement runs in its own subprocess (thread
counts and CPU flags are per process), after a warm-up (which also pays each library's
compilation; fedcharge's is printed); the kinds alternate ``--alternations`` times so that a slow
spell of a shared machine hits each alike, and the median of all repeats is reported. SB3 and SBX
come from the ``bench`` extra: ``pip install torch==2.13.0 -e ".[bench]"``.

Denormal floats: Adam moments of dead ReLU units decay into the denormal range after ~1k steps,
which made a PyTorch update several times slower. XLA's CPU code flushes denormals to zero (so
fedcharge and SBX never see them); SB3 does not, so SB3 is shown both as shipped and with
``torch.set_flush_denormal(True)`` set by hand (the fair like-for-like row).

Federation part: the paper run's end-to-end wall time beside the target (<= 60 s on the 2-core
development machine), then one short run per agent count (3, 6, 12: the paper's three user types
repeated) to show how a round's cost grows with the number of agents: the mean wall time of the
rounds after learning has started (rounds > ``--scale-from``; ``sac.learning_starts`` = 128
transitions is reached at about round 12), per round and per agent.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]

OBS_DIM = 29  # n + 6 with n = 23 hours of price history (docs/model.md §4)
A_LOW, A_HIGH = -0.2, 0.2


# =============================================================================== learner part
def _fill(n: int, seed: int = 0) -> dict[str, Any]:
    import numpy as np

    rng = np.random.default_rng(seed)
    return {
        "obs": rng.normal(size=(n, OBS_DIM)).astype(np.float32),
        "action": rng.uniform(A_LOW, A_HIGH, size=(n, 1)).astype(np.float32),
        "reward": rng.normal(size=n).astype(np.float32),
        "next_obs": rng.normal(size=(n, OBS_DIM)).astype(np.float32),
        "terminated": (rng.random(n) < 1 / 15).astype(np.float32),
    }


#: the SAC of every library alike: configs/paper.yaml's (batch 128, the plain critic, MSE, no transform)
BENCH_SAC = {"batch_size": 128, "critic": "q", "critic_loss": "mse", "obs_transform": "none", "lr_critic": 1e-2,
             "tau": 0.005, "learning_starts": 128, "target_entropy": None}


def _worker_fedcharge(threads: int, updates: int, repeats: int, warmup: int, fill: int) -> list[float]:
    from fedcharge.learner.runtime import configure

    configure(threads, "off")  # what every training process does first (no compilation cache: timed below)
    from fedcharge.config import SACConfig
    from fedcharge.learner import SACAgent

    agent = SACAgent(OBS_DIM, A_LOW, A_HIGH, SACConfig(**BENCH_SAC), seed=0)
    d = _fill(fill)
    agent.buffer.add_batch(d["obs"], d["action"], d["reward"], d["next_obs"], d["terminated"])
    t0 = time.perf_counter()
    agent.update(1)
    print(f"compile_s {time.perf_counter() - t0:.3f}", file=sys.stderr)
    agent.update(warmup)
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        agent.update(updates)
        rates.append(updates / (time.perf_counter() - t0))
    return rates


def _dummy_env() -> Any:
    import gymnasium as gym
    import numpy as np

    class _Dummy(gym.Env):
        observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
        action_space = gym.spaces.Box(A_LOW, A_HIGH, (1,), np.float32)

        def reset(self, *, seed=None, options=None):
            return np.zeros(OBS_DIM, np.float32), {}

        def step(self, action):
            return np.zeros(OBS_DIM, np.float32), 0.0, False, False, {}

    return _Dummy()


def _fill_sb3_buffer(rb: Any, fill: int) -> None:
    d = _fill(fill)
    rb.observations[:fill, 0] = d["obs"]
    rb.next_observations[:fill, 0] = d["next_obs"]
    rb.actions[:fill, 0] = d["action"]
    rb.rewards[:fill, 0] = d["reward"]
    rb.dones[:fill, 0] = d["terminated"]
    rb.pos = fill


def _worker_sbx(threads: int, updates: int, repeats: int, warmup: int, fill: int) -> list[float]:
    from fedcharge.learner.runtime import start

    start(threads)  # XLA's CPU threads, as for fedcharge (before JAX starts)
    from sbx import SAC

    from fedcharge.config import SACConfig

    cfg = SACConfig(**BENCH_SAC)
    model = SAC("MlpPolicy", _dummy_env(), learning_rate=cfg.lr_actor, qf_learning_rate=cfg.lr_critic,
                buffer_size=int(cfg.buffer_size), batch_size=cfg.batch_size, tau=cfg.tau, gamma=cfg.gamma,
                ent_coef=f"auto_{cfg.initial_alpha}", target_entropy="auto",
                policy_kwargs={"net_arch": {"pi": list(cfg.actor_hidden), "qf": list(cfg.critic_hidden)}},
                seed=0, verbose=0)
    # SBX compiles one program per number of gradient steps: the timed count once more, untimed
    return _time_sb3_model(model, fill, updates, repeats, [warmup, updates])


def _time_sb3_model(model: Any, fill: int, updates: int, repeats: int, warmups: list[int]) -> list[float]:
    """Updates/s of an SB3-API model (SB3 or SBX): its buffer filled, the warm-up trains untimed, then
    ``repeats`` timed calls of ``model.train(updates)``."""
    from stable_baselines3.common.logger import Logger

    model.set_logger(Logger(folder=None, output_formats=[]))
    _fill_sb3_buffer(model.replay_buffer, fill)
    for n in warmups:
        model.train(gradient_steps=n, batch_size=model.batch_size)
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        model.train(gradient_steps=updates, batch_size=model.batch_size)
        rates.append(updates / (time.perf_counter() - t0))
    return rates


def _worker_sb3(threads: int, updates: int, repeats: int, warmup: int, fill: int, ftz: bool) -> list[float]:
    logdir = tempfile.mkdtemp(prefix="fedcharge-bench-sb3-")
    os.environ["SB3_LOGDIR"] = logdir  # SB3 otherwise leaves /tmp/SB3-<date> folders behind
    try:
        import torch
        from stable_baselines3 import SAC

        from fedcharge.config import SACConfig

        torch.set_num_threads(threads)
        if ftz:
            torch.set_flush_denormal(True)
        cfg = SACConfig(**BENCH_SAC)
        model = SAC(
            "MlpPolicy",
            _dummy_env(),
            learning_rate=cfg.lr_actor,
            buffer_size=int(cfg.buffer_size),
            batch_size=cfg.batch_size,
            tau=cfg.tau,
            gamma=cfg.gamma,
            ent_coef=f"auto_{cfg.initial_alpha}",
            target_entropy="auto",
            policy_kwargs={"net_arch": {"pi": list(cfg.actor_hidden), "qf": list(cfg.critic_hidden)}},
            device="cpu",
            seed=0,
            verbose=0,
        )
        # SB3 has one learning rate for all optimisers; give each its own (docs/model.md §5) and keep them.
        for opt, lr in ((model.actor.optimizer, cfg.lr_actor), (model.critic.optimizer, cfg.lr_critic),
                        (model.ent_coef_optimizer, cfg.lr_alpha)):
            for g in opt.param_groups:
                g["lr"] = lr
        model._update_learning_rate = lambda optimizers: None  # type: ignore[method-assign]
        return _time_sb3_model(model, fill, updates, repeats, [warmup])
    finally:
        shutil.rmtree(logdir, ignore_errors=True)


def _worker_cmd(kind: str, threads: int, args: argparse.Namespace) -> list[str]:
    return [
        sys.executable, os.path.abspath(__file__), "--_worker", kind, "--threads", str(threads),
        "--updates", str(args.updates), "--repeats", str(args.repeats), "--warmup", str(args.warmup),
        "--fill", str(args.fill),
    ]


def _run_worker(kind: str, threads: int, args: argparse.Namespace) -> list[float]:
    res = subprocess.run(_worker_cmd(kind, threads, args), capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise RuntimeError(f"worker {kind} failed:\n{res.stderr[-3000:]}")
    for line in res.stderr.splitlines():
        if line.startswith("compile_s "):
            print(f"    ({kind}: first update, compilation included, {float(line.split()[1]):.2f} s)")
    return json.loads(res.stdout.strip().splitlines()[-1])


def _run_parallel(kind: str, procs: int, args: argparse.Namespace) -> float:
    """``procs`` single-thread workers of ``kind`` at once (one agent each, as the federation runs
    its agents): the sum of their median agent-updates/s."""
    running = [subprocess.Popen(_worker_cmd(kind, 1, args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
               for _ in range(procs)]
    total = 0.0
    for p in running:
        out, err = p.communicate()
        if p.returncode != 0:
            raise RuntimeError(f"worker {kind} failed:\n{err[-3000:]}")
        total += statistics.median(json.loads(out.strip().splitlines()[-1]))
    return total


KINDS = ("fedcharge", "sb3", "sb3-ftz", "sbx")


def bench_learner(args: argparse.Namespace) -> dict[str, Any]:
    """agent-updates/s of SACAgent, SB3 SAC (as shipped and with flush-denormal) and SBX SAC, per thread
    count; prints a table and the ratios."""
    print(f"== learner: agent-updates/s (batch 128, obs {OBS_DIM}, actor 4x128, critics 3x128; "
          f"{args.warmup} warm-up, median of {args.alternations} x {args.repeats} x {args.updates} updates) ==")
    results: dict[str, Any] = {}
    for threads in args.threads:
        rates: dict[str, list[float]] = {kind: [] for kind in KINDS}
        for _ in range(args.alternations):
            for kind in KINDS:
                rates[kind] += _run_worker(kind, threads, args)
        row = {kind: statistics.median(r) for kind, r in rates.items()}
        for kind in KINDS:
            print(f"  threads={threads}  {kind:<10} {row[kind]:8.1f} updates/s   "
                  f"(repeats: {', '.join(f'{r:.0f}' for r in rates[kind])})")
        print(f"  threads={threads}  ratio fedcharge / SB3 = {row['fedcharge'] / row['sb3']:.2f}x   "
              f"(vs SB3 with flush-denormal: {row['fedcharge'] / row['sb3-ftz']:.2f}x)")
        print(f"  threads={threads}  ratio fedcharge / SBX = {row['fedcharge'] / row['sbx']:.2f}x")
        results[f"threads={threads}"] = row
    if args.parallel > 1:
        row = {kind: _run_parallel(kind, args.parallel, args) for kind in KINDS}
        for kind, rate in row.items():
            print(f"  {args.parallel} agents at once, 1 thread each  {kind:<10} {rate:8.1f} agent-updates/s in all")
        print(f"  {args.parallel} agents at once  ratio fedcharge / SB3 = {row['fedcharge'] / row['sb3']:.2f}x   "
              f"(vs SB3 with flush-denormal: {row['fedcharge'] / row['sb3-ftz']:.2f}x)")
        print(f"  {args.parallel} agents at once  ratio fedcharge / SBX = {row['fedcharge'] / row['sbx']:.2f}x")
        results[f"parallel={args.parallel}"] = row
    for name, r in results.items():
        print(f"  target (fedcharge >= 4x SB3, >= 3x SB3 with flush-denormal, >= 1.0x SBX), {name}: "
              f"{r['fedcharge'] / r['sb3']:.2f}x / {r['fedcharge'] / r['sb3-ftz']:.2f}x / "
              f"{r['fedcharge'] / r['sbx']:.2f}x")
    return results


# =============================================================================== federation part
PAPER_TARGET_S = 60.0  # end-to-end wall time of the paper run on the 2-core development machine


def bench_federation(args: argparse.Namespace) -> dict[str, Any]:
    """Flower overhead per round and the end-to-end wall time, from ONE run of ``args.rounds``
    rounds of the paper configuration through the embedded runtime (what ``fedcharge train``
    runs; see benchmarks/flower_overhead.py for the definitions), then the agent-count rows."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from flower_overhead import run_once

    out: dict[str, Any] = {}
    if args.rounds > 0:
        label = f"paper run: {args.rounds} rounds x 3 agents (configs/paper.yaml, simulation runtime)"
        out["paper"] = res = run_once(args.rounds, "simulation", "file", str(REPO / "configs" / "paper.yaml"), label)
        verdict = "meets" if res["end_to_end_s"] <= PAPER_TARGET_S else "misses"
        print(f"  paper run end to end            {res['end_to_end_s']:8.2f} s   (target <= {PAPER_TARGET_S:.0f} s "
              f"for 250 rounds: {verdict} it{'' if args.rounds == 250 else f' at {args.rounds} rounds'})")
    if args.scale_rounds > 0:
        out["agents"] = bench_agent_scaling(args)
    return out


def bench_agent_scaling(args: argparse.Namespace) -> dict[str, Any]:
    """Wall time per round (s) of rounds > ``args.scale_from`` for 3, 6 and 12 agents, ``args.scale_rounds``
    rounds each (the paper config, its agents repeated); per agent and relative to 3 agents."""
    import csv
    import logging

    from fedcharge.config import load_config
    from fedcharge.launch.training import train

    logging.getLogger("flwr").setLevel(logging.WARNING)
    rows: dict[str, Any] = {}
    for n in args.scale_agents:
        cfg = load_config(REPO / "configs" / "paper.yaml")
        base = list(cfg.federation.agents)
        cfg.federation.agents = (base * (n // len(base) + 1))[:n]
        cfg.federation.num_rounds = args.scale_rounds
        if args.client_num_cpus is not None:  # Ray actors = floor(CPUs / client_num_cpus)
            cfg.federation.client_num_cpus = args.client_num_cpus
        cfg.federation.share_metrics = sorted(set(cfg.federation.share_metrics) | {"train-time", "state-time"})
        with tempfile.TemporaryDirectory(prefix="fcbench-") as d:
            t0 = time.perf_counter()
            train(cfg, Path(d) / "run", progress=False)
            total = time.perf_counter() - t0
            with (Path(d) / "run" / "rounds.csv").open(newline="") as f:
                later = [r for r in csv.DictReader(f) if int(r["round"]) > args.scale_from]
        wall = statistics.mean(float(r["wall_s"]) for r in later)
        rows[str(n)] = {"agents": n, "round_wall_s": wall, "per_agent_s": wall / n, "end_to_end_s": total,
                        "train_time_max_s": statistics.mean(float(r["train_time_max"]) for r in later)}
    print(f"\n== wall time per round by number of agents ({args.scale_rounds} rounds each, mean of rounds "
          f"{args.scale_from + 1}..{args.scale_rounds}, after learning starts; configs/paper.yaml, simulation runtime"
          + (f", client_num_cpus {args.client_num_cpus:g}" if args.client_num_cpus is not None else "") + ")")
    print(f"  {'agents':>6} {'s/round':>9} {'s/round/agent':>14} {'x 3 agents':>11} "
          f"{'slowest client':>15} {'end to end':>11}")
    first = next(iter(rows.values()))
    for r in rows.values():
        r["ratio_vs_first"] = r["round_wall_s"] / first["round_wall_s"]
        print(f"  {r['agents']:>6} {r['round_wall_s']:>9.3f} {r['per_agent_s']:>14.4f} {r['ratio_vs_first']:>10.2f}x "
              f"{r['train_time_max_s']:>13.3f} s {r['end_to_end_s']:>9.1f} s")
    print(f"  (linear in the agents: 'x 3 agents' = agents / {first['agents']}; s/round/agent stays flat)")
    return rows


# =============================================================================== main
def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--only", choices=["learner", "federation"], default=None)
    p.add_argument("--rounds", type=int, default=250, help="rounds of the paper run (federation part)")
    p.add_argument("--scale-rounds", type=int, default=30, help="rounds of each agent-count run (0: none)")
    p.add_argument("--scale-from", type=int, default=15, help="agent-count runs: rounds after this one are timed")
    p.add_argument("--scale-agents", type=int, nargs="+", default=[3, 6, 12], help="agent counts")
    p.add_argument("--client-num-cpus", type=float, default=None,
                   help="federation.client_num_cpus of the agent-count runs (default: the config's)")
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2],
                   help="thread counts per process (learner: XLA's CPU threads; torch's for SB3)")
    p.add_argument("--updates", type=int, default=500, help="updates per timed repeat (learner)")
    p.add_argument("--repeats", type=int, default=3, help="timed repeats per worker process")
    p.add_argument("--alternations", type=int, default=3,
                   help="worker processes per library, the libraries taking turns (learner)")
    p.add_argument("--warmup", type=int, default=1500,
                   help="updates before timing (long enough for denormals to appear in Adam's moments)")
    p.add_argument("--fill", type=int, default=10_000, help="random transitions in the replay buffer")
    p.add_argument("--parallel", type=int, default=os.cpu_count() or 1,
                   help="also run this many single-thread agents at once, each library alike (1: skip)")
    p.add_argument("--json", default=None, help="also write the figures to this JSON file")
    p.add_argument("--_worker", choices=list(KINDS), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args._worker:
        t = args.threads[0]
        if args._worker == "fedcharge":
            rates = _worker_fedcharge(t, args.updates, args.repeats, args.warmup, args.fill)
        elif args._worker == "sbx":
            rates = _worker_sbx(t, args.updates, args.repeats, args.warmup, args.fill)
        else:
            rates = _worker_sb3(t, args.updates, args.repeats, args.warmup, args.fill, ftz=args._worker == "sb3-ftz")
        print(json.dumps(rates))
        return
    out: dict[str, Any] = {}
    if args.only in (None, "learner"):
        out["learner"] = bench_learner(args)
    if args.only in (None, "federation"):
        out["federation"] = bench_federation(args)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
