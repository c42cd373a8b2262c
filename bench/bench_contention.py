"""Forward latency of the served model with and without a competing busy process, for torch
thread counts, OpenMP wait policies and worker counts: the measurement behind the threading rule
of docs/operations.md.

    python bench/bench_contention.py                      # full matrix, a few minutes
    python bench/bench_contention.py --quick              # 3 timed passes per case, smoke check
    python bench/bench_contention.py --threads 1,2 --wait-policies default,PASSIVE \\
        --workers 1,2 --busy 0,1 --repeats 30 --json /tmp/contention.json

Every case runs in fresh processes, because ``OMP_WAIT_POLICY`` is read once when the OpenMP
runtime starts: ``--workers`` W processes (as ``SSP_WORKERS``) each load the model, set
``torch.set_num_threads(T)`` on one dedicated torch thread (as the service's registry does) and
time ``--repeats`` forward passes of one ``--agents``-agent window, all W at once; meanwhile
``--busy`` B other processes spin on a core each (the "busy core elsewhere on the machine", or a
neighbour under the same CPU quota). A case stops early after ``--max-case-s`` seconds of timed
passes (the slow cases take seconds per pass). Prints, per case, the median, p90 and max ms over
all workers' passes, and per (threads, policy, workers) the slowdown busy/idle of the median.
Run it on an otherwise idle machine; it warns when the load average says otherwise.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
POLICY_DEFAULT = "default"  # OMP_WAIT_POLICY unset
SPIN = "print('spinning', flush=True)\nwhile True: pass"  # one busy process


def _csv(kind: type) -> Any:
    return lambda text: [kind(x) for x in text.split(",") if x.strip()]


def child(args: argparse.Namespace) -> None:
    """One worker: time the forward pass on a dedicated torch thread; JSON on stdout."""
    import numpy as np
    import torch

    sys.path.insert(0, str(REPO / "loadtest"))
    sys.path.insert(0, str(REPO))
    from payloads import build_agents

    from ssp.contracts.predictor import WindowInput
    from ssp.core.geometry import Window
    from ssp.registry import load_predictor

    out: dict[str, Any] = {}

    def run() -> None:
        torch.set_num_threads(args.child_threads)
        pred = load_predictor(args.model)  # field or read-out model: its own stages
        tracks = build_agents(args.agents)
        c = np.nanmean(tracks[:, -1], 0)
        half = pred.spec.extent_m / 2
        inputs = pred.rasterise([WindowInput(Window(c[0] - half, c[1] - half, pred.spec),
                                             tracks)])
        for _ in range(args.warmup):
            pred.forward(*inputs)
        # All workers of a case start timing together (a file the parent creates).
        go = Path(args.go_file)
        print(json.dumps({"ready": True}), flush=True)
        while not go.exists():
            time.sleep(0.01)
        ms: list[float] = []
        t_end = time.perf_counter() + args.max_case_s
        while len(ms) < args.repeats and time.perf_counter() < t_end:
            t0 = time.perf_counter()
            pred.forward(*inputs)
            ms.append((time.perf_counter() - t0) * 1e3)
        out.update(ms=ms, threads=torch.get_num_threads())

    t = threading.Thread(target=run)
    t.start()
    t.join()
    print(json.dumps(out), flush=True)


def run_case(args: argparse.Namespace, threads: int, policy: str, workers: int, busy: int,
             tmp: Path) -> dict[str, Any]:
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    env.pop("OMP_WAIT_POLICY", None)
    if policy != POLICY_DEFAULT:
        env["OMP_WAIT_POLICY"] = policy
    go = tmp / f"go-{threads}-{policy}-{workers}-{busy}"
    go.unlink(missing_ok=True)
    cmd = [sys.executable, __file__, "--child", "--child-threads", str(threads),
           "--model", args.model, "--agents", str(args.agents), "--repeats", str(args.repeats),
           "--warmup", str(args.warmup), "--max-case-s", str(args.max_case_s),
           "--go-file", str(go)]
    procs = [subprocess.Popen(cmd, env=env, cwd=REPO, stdout=subprocess.PIPE, text=True)
             for _ in range(workers)]
    spinners: list[subprocess.Popen] = []
    try:
        for p in procs:  # each prints {"ready": true} once loaded and warmed up
            line = p.stdout.readline()
            if not line:
                raise RuntimeError(f"worker exited with {p.wait()}")
        # The busy processes spin from just before the timed passes (not while the workers
        # load: that is not measured), each once it has said it runs.
        spinners = [subprocess.Popen([sys.executable, "-c", SPIN], stdout=subprocess.PIPE)
                    for _ in range(busy)]
        for s in spinners:
            if not s.stdout.readline():
                raise RuntimeError(f"busy process exited with {s.wait()}")
        go.touch()
        results = [json.loads(p.communicate(timeout=args.max_case_s + 120)[0].splitlines()[-1])
                   for p in procs]
    finally:
        for p in procs + spinners:
            if p.poll() is None:
                p.kill()
                p.wait()
        go.unlink(missing_ok=True)
    ms = sorted(x for r in results for x in r["ms"])
    assert all(r["threads"] == threads for r in results), results
    return {"threads": threads, "wait_policy": policy, "workers": workers, "busy": busy,
            "passes": len(ms), "median_ms": statistics.median(ms),
            "p90_ms": ms[min(len(ms) - 1, int(0.9 * len(ms)))], "max_ms": ms[-1]}


def markdown(rows: list[dict[str, Any]]) -> str:
    lines = ["| torch threads | OMP_WAIT_POLICY | workers | busy processes | passes | median ms "
             "| p90 ms | max ms | median busy / idle |", "|---:|---|---:|---:|---:|---:|---:|"
             "---:|---:|"]
    idle = {(r["threads"], r["wait_policy"], r["workers"]): r["median_ms"]
            for r in rows if r["busy"] == 0}
    for r in rows:
        base = idle.get((r["threads"], r["wait_policy"], r["workers"]))
        ratio = f"{r['median_ms'] / base:.2f}" if base and r["busy"] else ""
        lines.append(f"| {r['threads']} | {r['wait_policy']} | {r['workers']} | {r['busy']} | "
                     f"{r['passes']} | {r['median_ms']:.1f} | {r['p90_ms']:.1f} | "
                     f"{r['max_ms']:.1f} | {ratio} |")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="model_store/ssp-all")
    ap.add_argument("--agents", type=int, default=4, help="agents of the timed window")
    ap.add_argument("--threads", type=_csv(int), default=[1, 2])
    ap.add_argument("--wait-policies", type=_csv(str), default=[POLICY_DEFAULT, "PASSIVE",
                                                                 "ACTIVE"])
    ap.add_argument("--workers", type=_csv(int), default=[1, 2])
    ap.add_argument("--busy", type=_csv(int), default=[0, 1])
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--max-case-s", type=float, default=30.0)
    ap.add_argument("--quick", action="store_true",
                    help="3 passes (1 warm-up) per case, at most 5 s each")
    ap.add_argument("--json", default=None, help="also write the rows here")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--child-threads", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--go-file", default="", help=argparse.SUPPRESS)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.child:
        child(args)
        return 0
    if args.quick:
        args.repeats, args.warmup, args.max_case_s = 3, 1, 5.0
    load1 = os.getloadavg()[0]
    import torch

    print(f"{args.model}: forward of one {args.agents}-agent window; {os.cpu_count()} cores, "
          f"torch {torch.__version__}, load average {load1:.2f} at start")
    if load1 > 0.5:
        print(f"WARNING: load average {load1:.2f}: the machine is not idle, the numbers are "
              "not the ones the threading rule needs", file=sys.stderr)
    rows = []
    # the cases' start files: a directory of this run's own (another run may be going on)
    with tempfile.TemporaryDirectory(prefix="ssp-contention-") as tmp:
        for t, pol, w, b in itertools.product(args.threads, args.wait_policies, args.workers,
                                              args.busy):
            rows.append(run_case(args, t, pol, w, b, Path(tmp)))
            r = rows[-1]
            print(f"  threads {t} {pol} workers {w} busy {b}: median {r['median_ms']:.1f} ms "
                  f"({r['passes']} passes)", flush=True)
    print()
    print(markdown(rows))
    if args.json:
        Path(args.json).write_text(json.dumps({"model": args.model, "agents": args.agents,
                                               "cores": os.cpu_count(), "load1": load1,
                                               "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
