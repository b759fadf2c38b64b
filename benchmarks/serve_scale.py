"""One `fedcharge serve` process and many simulated charge points: latency and memory. Prints figures; not a test.

    python benchmarks/serve_scale.py                        # 1000 charge points, the first 24 hours of the week
    python benchmarks/serve_scale.py --charge-points 100 --hours 48 --controller mpc

Trains a 2-round run of fedcharge's default set-up (the embedded price model) unless ``--run DIR`` is given,
writes a charge-point file of N ids (the run's user types in turn), starts ``fedcharge serve RUN`` in its own
process (the policy in control, one call per control step for all the hour's sessions) and
``fedcharge charge-point RUN --hours H`` in another (N simulated EVs over OCPP 2.1, each EV's week as
``simulate-week`` simulates it, the EVs keeping one clock: an hour starts once every EV has its profile).
Printed: the seconds the H hours took, the hours plugged in, p50 / p99 of the time from an EV's message of an
hour to that hour's profile as the CSMS logs it (the message handled to the profile's frame written), for the
hourly readings and for the plug-ins (the charging needs to the session's first profile: its environment and
forecast are built first) apart, and as the EVs see it (the simulator's own queueing included), and the CSMS
process's peak resident memory (sampled from /proc every 0.2 s).
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
from fleet_scale import _rss_kib  # noqa: E402  (a process's resident memory from /proc)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--charge-points", type=int, default=1000)
    ap.add_argument("--hours", type=int, default=24)
    ap.add_argument("--controller", default="policy")
    ap.add_argument("--run", type=Path, default=None, help="a trained run (default: train 2 rounds of the default)")
    ap.add_argument("--out", type=Path, default=Path("/tmp/fedcharge-serve-scale"))
    args = ap.parse_args(argv)
    from fedcharge.launch.supervisor import free_port, wait_port

    args.out.mkdir(parents=True, exist_ok=True)
    run = args.run
    if run is None:
        run = args.out / "run"
        if not (run / "run.json").is_file():
            subprocess.run([str(BIN / "fedcharge"), "train", "--out", str(run), "--rounds", "2", "--overwrite"],
                           check=True, capture_output=True)
    cps = args.out / "charge_points.txt"
    cps.write_text("".join(f"cp-{i:04d}\n" for i in range(args.charge_points)))
    db = args.out / "serve.sqlite"
    for p in (db, Path(f"{db}-wal"), Path(f"{db}-shm")):
        p.unlink(missing_ok=True)
    port = free_port()
    log = (args.out / "serve.log").open("w")
    srv = subprocess.Popen([str(BIN / "fedcharge"), "serve", str(run), "--charge-points", str(cps), "--port",
                            str(port), "--controller", args.controller, "--db", str(db)],
                           stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                           env=dict(os.environ, COLUMNS="200"))
    peak = [0]
    done = threading.Event()

    def sample() -> None:
        while not done.is_set():
            peak[0] = max(peak[0], _rss_kib(srv.pid))
            time.sleep(0.2)

    try:
        wait_port(port, srv, 120, "fedcharge serve", args.out / "serve.log")
        threading.Thread(target=sample, daemon=True).start()
        t0 = time.perf_counter()
        sim = subprocess.run([str(BIN / "fedcharge"), "charge-point", str(run), "--charge-points", str(cps), "--url",
                              f"ws://127.0.0.1:{port}", "--hours", str(args.hours)], capture_output=True, text=True,
                             env=dict(os.environ, COLUMNS="400"))
        wall = time.perf_counter() - t0
        if sim.returncode:
            raise SystemExit(f"fedcharge charge-point failed:\n{sim.stdout[-3000:]}\n{sim.stderr[-3000:]}")
    finally:
        done.set()
        srv.send_signal(signal.SIGTERM)
        try:
            srv.wait(60)
        except subprocess.TimeoutExpired:
            os.killpg(srv.pid, signal.SIGKILL)
        log.close()
    text = " ".join(sim.stdout.split())
    m = re.search(r"(\d+) hours plugged in.*p50 ([\d.]+) ms, p99 ([\d.]+) ms \((\d+) hours\)", text)
    print(f"\n== {args.charge_points} charge points (OCPP 2.1), {args.controller} in control, the first {args.hours} "
          f"hours of the week: {wall:.1f} s")
    served = " ".join((args.out / "serve.log").read_text().split())
    c = re.search(r"control latency, a reading to its hour's profile: p50 ([\d.]+) ms, p99 ([\d.]+) ms over (\d+)",
                  served)
    g = re.search(r"control latency, a plug-in's charging needs to its first profile: p50 ([\d.]+) ms, p99 ([\d.]+) "
                  r"ms over (\d+)", served)
    if m and c and g:
        print(f"hours plugged in {m.group(1)}; CSMS: a reading to its hour's profile p50 {c.group(1)} ms, p99 "
              f"{c.group(2)} ms ({c.group(3)} steps); a plug-in's charging needs to its first profile p50 "
              f"{g.group(1)} ms, p99 {g.group(2)} ms ({g.group(3)} plug-ins); seen by the EVs (the simulator's own "
              f"queueing included): p50 {m.group(2)} ms, p99 {m.group(3)} ms; CSMS peak memory "
              f"{peak[0] / 1024:.0f} MiB")
    else:
        print(text[-2000:], served[-2000:])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
