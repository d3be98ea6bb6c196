"""The test suite on a busy machine: competitor processes keep every CPU busy at the tests' own
priority (one CPU-bound loop per CPU, plus a memory-bandwidth hog copying arrays larger than the
caches) while the suite runs, in random order, as ``make test`` runs it.

``python -m bench.busy [--runs N] [--cpu-hogs K] [--memory-mb M] [-- PYTEST ARGS]`` (``make
test-busy``) prints one JSON object: per run its seed, result line, exit code, duration and the
load average seen (sampled every LOAD_SAMPLE_S), then whether every run passed. Exit code 0 only
if all did. The competitors are started before each run and killed after it (also on Ctrl-C)."""
from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LOAD_SAMPLE_S = 5.0
RESULT_LINE = re.compile(r"^=+ (.* in [\d.]+s.*) =+$")
SEED_LINE = re.compile(r"Using --randomly-seed=(\d+)")


def cpu_hog() -> None:
    """A CPU-bound loop (runs until killed)."""
    x = 0
    while True:
        x = (x * 1103515245 + 12345) & 0xFFFFFFFF


def memory_hog(megabytes: int) -> None:
    """Copies between two buffers of ``megabytes`` each, far larger than the caches (until killed)."""
    import numpy as np
    a = np.ones(megabytes * 2 ** 20 // 8)
    b = np.empty_like(a)
    while True:
        np.copyto(b, a)
        np.copyto(a, b)


def start_competitors(cpu_hogs: int, memory_mb: int) -> list[subprocess.Popen]:
    """``cpu_hogs`` CPU loops and (``memory_mb`` > 0) one memory hog, as processes at this priority."""
    code = ["from bench.busy import cpu_hog; cpu_hog()"] * cpu_hogs
    if memory_mb > 0:
        code.append(f"from bench.busy import memory_hog; memory_hog({memory_mb})")
    return [subprocess.Popen([sys.executable, "-c", c], cwd=ROOT, stdin=subprocess.DEVNULL,
                             stdout=subprocess.DEVNULL, start_new_session=True) for c in code]


def stop_competitors(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
        p.wait()


def _sample_load(stop: threading.Event, samples: list[float]) -> None:
    while not stop.wait(LOAD_SAMPLE_S):
        samples.append(os.getloadavg()[0])


def run_suite(pytest_args: list[str], cpu_hogs: int, memory_mb: int) -> dict:
    """One suite run beside the competitors: its seed, result line, exit code, duration and load."""
    competitors = start_competitors(cpu_hogs, memory_mb)
    stop, samples = threading.Event(), []
    sampler = threading.Thread(target=_sample_load, args=(stop, samples), daemon=True)
    sampler.start()
    start = time.monotonic()
    lines: list[str] = []
    try:
        suite = subprocess.Popen([sys.executable, "-m", "pytest", "-p", "randomly", *pytest_args], cwd=ROOT,
                                 stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        for line in suite.stdout:
            sys.stderr.write(line)  # the suite's own output, as it comes
            lines.append(line.rstrip("\n"))
        code = suite.wait()
    finally:
        stop.set()
        stop_competitors(competitors)
    duration = time.monotonic() - start
    seed = next((m.group(1) for line in lines if (m := SEED_LINE.search(line))), None)
    result = next((m.group(1) for line in reversed(lines) if (m := RESULT_LINE.match(line))), None)
    return {"seed": seed, "result": result, "exit_code": code, "duration_s": round(duration, 1),
            "load_average": {"mean": round(sum(samples) / len(samples), 2) if samples else None,
                             "max": max(samples, default=None)}}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.busy", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=1, help="suite runs in a row (default 1)")
    p.add_argument("--cpu-hogs", type=int, default=os.cpu_count() or 1,
                   help="CPU-bound competitors (default: one per CPU)")
    p.add_argument("--memory-mb", type=int, default=256, help="each buffer of the memory hog, MiB (0: none)")
    p.add_argument("pytest_args", nargs="*", help="after --: passed to pytest")
    args = p.parse_args(argv)
    if args.runs < 1 or args.cpu_hogs < 0 or args.memory_mb < 0:
        p.error("--runs must be at least 1, --cpu-hogs and --memory-mb at least 0")
    runs = []
    for _ in range(args.runs):
        runs.append(run_suite(args.pytest_args, args.cpu_hogs, args.memory_mb))
        print(json.dumps(runs[-1]), file=sys.stderr, flush=True)
    passed = all(r["exit_code"] == 0 for r in runs)
    print(json.dumps({"cpus": os.cpu_count(), "cpu_hogs": args.cpu_hogs, "memory_mb": args.memory_mb,
                      "runs": runs, "all_passed": passed}, indent=2))
    return 0 if passed else 1


if __name__ == "__main__":
    sys.exit(main())
