"""The queue's overhead: a job through the service against ``treecore run`` in-process.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_service.py [--repeats 3] [--size 512]

Starts its own redis-server on a free port, one Celery worker (prefork, 2 processes) and
uvicorn; uploads the 24-view synthetic tree, polls to success; alternates with in-process
runs of the same set so both see the same machine load. Prints medians and the ratio.
"""
from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

from common import synthetic_set

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait(cond, timeout, what):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            if cond():
                return
        except (httpx.HTTPError, OSError):
            pass
        time.sleep(0.1)
    raise SystemExit(f"timed out waiting for {what}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--size", type=int, default=512)
    args = ap.parse_args()
    photos = synthetic_set(size=args.size)
    tmp = Path(tempfile.mkdtemp(prefix="treecore-bench-service-"))
    rport, aport = free_port(), free_port()
    env = {**os.environ, "TREECORE_REDIS_URL": f"redis://127.0.0.1:{rport}/0",
           "TREECORE_DATA_DIR": str(tmp / "jobs"), "OPENBLAS_NUM_THREADS": "1"}
    procs = [subprocess.Popen(["redis-server", "--port", str(rport), "--bind", "127.0.0.1", "--save", "",
                               "--appendonly", "no"], stdout=subprocess.DEVNULL)]
    try:
        procs.append(subprocess.Popen([sys.executable, "-m", "celery", "-A", "worker.app", "worker",
                                       "--concurrency", "2", "--loglevel", "WARNING"], cwd=ROOT, env=env,
                                      stdout=open(tmp / "worker.log", "w"), stderr=subprocess.STDOUT))
        procs.append(subprocess.Popen([sys.executable, "-m", "uvicorn", "service.app:app", "--port",
                                       str(aport), "--log-level", "warning"], cwd=ROOT, env=env,
                                      stdout=open(tmp / "api.log", "w"), stderr=subprocess.STDOUT))
        base = f"http://127.0.0.1:{aport}"
        wait(lambda: httpx.get(f"{base}/healthz").status_code == 200, 60, "the API")
        files = sorted((photos / "train").glob("*.png"))
        service, inproc = [], []
        for k in range(args.repeats + 1):  # the first pair warms caches and is not counted
            t0 = time.perf_counter()
            up = [("photos", (p.name, p.read_bytes(), "image/png")) for p in files]
            up.append(("cameras", ("transforms_train.json", (photos / "transforms_train.json").read_bytes(),
                                   "application/json")))
            r = httpx.post(f"{base}/jobs", files=up, timeout=120)
            r.raise_for_status()
            job = r.json()["id"]
            state = {}

            def done():
                state.update(httpx.get(f"{base}/jobs/{job}", timeout=10).json())
                return state.get("state") in ("succeeded", "failed")
            wait(done, 900, "the job")
            if state["state"] != "succeeded":
                raise SystemExit(f"job failed: {state.get('error')}")
            dt_service = time.perf_counter() - t0
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "treecore.cli", "run", str(photos), "--out",
                            str(tmp / f"inproc-{k}")], check=True, env=env, capture_output=True)
            dt_inproc = time.perf_counter() - t0
            print(f"run {k}: service job {dt_service:.1f} s, in-process treecore run {dt_inproc:.1f} s"
                  + ("  (warm-up, not counted)" if k == 0 else ""), flush=True)
            if k:
                service.append(dt_service)
                inproc.append(dt_inproc)
        s, i = statistics.median(service), statistics.median(inproc)
        print(f"median: service {s:.1f} s, in-process {i:.1f} s, ratio {s / i:.2f}")
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()


if __name__ == "__main__":
    main()
