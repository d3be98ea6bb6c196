"""``mrrctl bench NAME``: run a benchmark of ``bench/`` and print its result as one JSON object."""
from __future__ import annotations

import importlib
import json

# bench name -> module bench.<name> providing add_arguments(parser) and run(args) -> dict
BENCHES = ["control", "loop", "soak", "identify"]


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("bench", help="run a benchmark and print one JSON object",
                              description="Benchmarks print one JSON object (timings, bound tightness, ...).")
    sub = p.add_subparsers(dest="bench", required=True, metavar="NAME")
    for name in BENCHES:
        mod = importlib.import_module(f"bench.{name}")
        bp = sub.add_parser(name, help=mod.__doc__.splitlines()[0], description=mod.__doc__)
        mod.add_arguments(bp)
        bp.add_argument("--json", action="store_true", help="compact one-line JSON (default: indented)")


def run(args) -> int:
    result = importlib.import_module(f"bench.{args.bench}").run(args)
    print(json.dumps(result) if args.json else json.dumps(result, indent=2))
    return 0
