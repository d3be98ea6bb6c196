"""``mrrctl watch [--json] [--count N] [--robot NAME] [--api URL]``: the controller's diagnostics, live from the
bus, and the robot's topology (detected, pending, policy) from config_api's GET /topology."""
from __future__ import annotations

import argparse
import json
import queue
import sys
import time
from dataclasses import asdict

import httpx

from services.bus import close_session, open_session
from shared.core.errors import InputError
from shared.wire.keys import robot_keys
from shared.wire.messages import Diagnostics, decode

REFRESH_S = 0.2  # table redraws at most this often
TOPOLOGY_REFRESH_S = 1.0  # GET /topology at most this often
TOPOLOGY_TIMEOUT_S = 2.0  # and waits this long for it (a loaded machine)


def topology_line(api: str) -> str:
    """The detected topology, the pending one and the policy, as config_api reports them."""
    try:
        t = httpx.get(f"{api}/topology", timeout=TOPOLOGY_TIMEOUT_S).raise_for_status().json()
    except (httpx.HTTPError, ValueError) as e:
        return f"topology: not available from {api} ({type(e).__name__})"
    d, p = t["detected"], t["pending"]
    detected = "none" if d is None else f"{d['seq']} {d['library']} {d['modules']} {d['status']}" + (
        f" ({d['reason']})" if d["reason"] else "")
    pending = "none" if p is None else f"{p['seq']} {p['modules']} (POST /topology/{p['seq']}/accept)"
    dropped = ", ".join(f"{k} {v}" for k, v in t["dropped"].items()) or "none"  # malformed topologies
    return f"topology {detected}   pending {pending}   policy {t['policy']}   dropped {dropped}"


def table(msg: Diagnostics, key: str, received: int, topology: str = "") -> str:
    psd = "-" if msg.psd_max is None else f"{msg.psd_max:.4g}"
    dropped = ", ".join(f"{k} {v}" for k, v in msg.dropped.items()) or "none"
    counts = ", ".join(f"{k} {v}" for k, v in sorted(msg.flag_counts.items())) or "none"
    lines = [f"{key}   ({received} messages)",
             f"deployment {msg.deployment_id or '-'}   mode {msg.mode}   t {msg.time:.3f} s   dof {msg.dof}",
             f"error norm {msg.error_norm:.3e} rad   kappa_C {msg.kappa_c:.4g}   kappa_eff {msg.kappa_eff:.4g}   "
             f"||rho|| {msg.rho_norm:.4g}   max PSD {psd}",
             f"loop p50 {msg.loop_us_p50:.0f} us   p99 {msg.loop_us_p99:.0f} us   missed {msg.missed_deadlines} "
             f"of {msg.cycles} cycles   rate-limited {msg.rate_limited}   dropped {dropped}",
             f"flags {', '.join(msg.flags) or 'none'}   raised since start {counts}",
             *([topology] if topology else []), "",
             f"{'joint':>5} {'q rad':>10} {'q_d rad':>10} {'error':>10}"]
    lines += [f"{i + 1:>5} {q:>10.4f} {qd:>10.4f} {qd - q:>10.2e}" for i, (q, qd) in enumerate(zip(msg.q, msg.q_d))]
    return "\n".join(lines)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("watch", help="show the controller's diagnostics live",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robot", default="mrr", help="robot name (default mrr)")
    p.add_argument("--json", action="store_true", help="one JSON object per message instead of a table")
    p.add_argument("--count", type=int, metavar="N", help="exit after N messages")
    p.add_argument("--timeout", type=float, metavar="S",
                   help="exit 1 if no message arrives for S seconds (default: 10 with --count, else wait)")
    p.add_argument("--zenoh", default=None, metavar="CONFIG", help="Zenoh JSON5 config (services/bus.py)")
    p.add_argument("--api", default="http://127.0.0.1:8000", help="config_api URL for the topology line of the "
                                                                  "table (default http://127.0.0.1:8000)")


def run(args: argparse.Namespace) -> int:
    if args.count is not None and args.count < 1:
        raise InputError("--count", f"must be at least 1, got {args.count}")
    timeout = args.timeout if args.timeout is not None else (10.0 if args.count is not None else None)
    key = robot_keys(args.robot).diagnostics
    inbox: queue.Queue = queue.Queue()
    session = open_session(args.zenoh)
    subscriber = session.declare_subscriber(key, lambda sample: inbox.put(sample.payload.to_bytes()))
    terminal = sys.stdout.isatty() and not args.json
    received, last_draw, last_topology, topology = 0, 0.0, -TOPOLOGY_REFRESH_S, ""
    try:
        if not args.json:
            print(f"waiting for diagnostics on {key} ...", flush=True)
        while args.count is None or received < args.count:
            try:
                data = inbox.get(timeout=timeout)
            except queue.Empty:
                print(f"mrrctl watch: no diagnostics on {key} for {timeout:g} s", file=sys.stderr)
                return 1
            try:
                msg = decode(data, Diagnostics)
            except InputError as e:
                print(f"mrrctl watch: rejected a message: {e}", file=sys.stderr)
                continue
            received += 1
            if args.json:
                print(json.dumps(asdict(msg)), flush=True)
            elif time.monotonic() - last_draw >= REFRESH_S or received == args.count:
                last_draw = time.monotonic()
                if last_draw - last_topology >= TOPOLOGY_REFRESH_S:
                    last_topology, topology = last_draw, topology_line(args.api)
                text = table(msg, key, received, topology)
                print(f"\x1b[H\x1b[2J{text}" if terminal else f"{text}\n", flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        subscriber.undeclare()
        close_session(session)
    return 0
