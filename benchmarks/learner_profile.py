"""Where one SAC update's time goes, op by op of the compiled program. Prints figures; not a test.

    python benchmarks/learner_profile.py                 # 200 updates of train_throughput.py's learner
    python benchmarks/learner_profile.py --updates 500 --top 15

The learner of ``train_throughput.py --only learner`` (the paper's networks, batch 128, the plain
critic, one thread), warmed up, then ``--updates`` gradient steps (one compiled call) under JAX's
profiler with XLA's per-operation trace events on (``--xla_cpu_enable_xprof_traceme``). The
operations of the compiled program are grouped by kind: ``dot`` (matrix products XLA runs with
Eigen), ``ynn_fusion`` (matrix products it hands to YNNPACK), ``while`` (the PRNG's rolled
Threefry loops), ``copy``, and XLA's elementwise fusions (named after their first operations, e.g.
``multiply_add_fusion``: Adam and Polyak). Per update: the count and microseconds of each kind,
and its share of the time inside the program. The profiler slows the program down by ~10-20 %;
the shares are what to read.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
# XLA reads its flags when its backend starts: before anything imports jax
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_enable_xprof_traceme=true").strip()

_OUTER = {"ThunkExecutor::Execute", "ThunkExecutor::Execute (wait for completion)",
          "CommonPjRtLoadedExecutable::ExecuteHelperOnSingleDevice"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--updates", type=int, default=200, help="gradient steps profiled (one compiled call)")
    ap.add_argument("--top", type=int, default=12, help="kinds of operation listed")
    args = ap.parse_args()

    from fedcharge.learner.runtime import configure

    configure(1, "off")
    import jax

    from fedcharge.config import SACConfig
    from fedcharge.learner import SACAgent
    from train_throughput import A_HIGH, A_LOW, BENCH_SAC, OBS_DIM, _fill

    agent = SACAgent(OBS_DIM, A_LOW, A_HIGH, SACConfig(**BENCH_SAC), seed=0)
    d = _fill(20_000)
    agent.buffer.add_batch(d["obs"], d["action"], d["reward"], d["next_obs"], d["terminated"])
    agent.update(1)
    agent.update(500)
    with tempfile.TemporaryDirectory(prefix="fedcharge-profile-") as tmp:
        with jax.profiler.trace(tmp, create_perfetto_trace=True):
            t0 = time.perf_counter()
            agent.update(args.updates)
            wall = time.perf_counter() - t0
        traces = glob.glob(os.path.join(tmp, "**", "*.trace.json.gz"), recursive=True)
        if not traces:
            sys.exit("learner_profile: JAX's profiler wrote no trace (is this jaxlib built with its profiler?)")
        with gzip.open(traces[0]) as fh:
            events = json.load(fh)
    events = events["traceEvents"] if isinstance(events, dict) else events

    kinds: dict[str, list[float]] = collections.defaultdict(lambda: [0, 0.0])
    for e in events:
        name = e.get("name", "")
        if e.get("ph") != "X" or name.startswith("$") or name in _OUTER or name.startswith(("Pjit", "end: ")):
            continue
        kind = re.sub(r"[._]?\d+$", "", name)
        kinds[kind][0] += 1
        kinds[kind][1] += e.get("dur", 0.0)
    inside = sum(us for _, us in kinds.values())
    n = args.updates
    print(f"== one SAC update, op by op ({n} updates profiled: {wall / n * 1e3:.2f} ms an update under the "
          f"profiler, {inside / n / 1e3:.2f} ms of it in the program's operations) ==")
    print(f"  {'kind':32s} {'ops/update':>10s} {'us/update':>10s} {'share':>7s}")
    ranked = sorted(kinds.items(), key=lambda kv: -kv[1][1])
    for kind, (count, us) in ranked[:args.top]:
        print(f"  {kind:32s} {count / n:10.1f} {us / n:10.1f} {us / inside:7.1%}")
    rest = ranked[args.top:]
    if rest:
        print(f"  {'(the other ' + str(len(rest)) + ' kinds)':32s} {sum(c for _, (c, _) in rest) / n:10.1f} "
              f"{sum(u for _, (_, u) in rest) / n:10.1f} {sum(u for _, (_, u) in rest) / inside:7.1%}")


if __name__ == "__main__":
    main()
