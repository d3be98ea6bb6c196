"""``mrrctl bench NAME``: run a benchmark of ``bench/`` and print its result as one JSON object."""
from __future__ import annotations

import json

from bench import control, identify, loop, soak

# bench name -> module of bench/ providing add_arguments(parser) and run(args) -> dict (the CLI is the one
# layer above bench/: the import contracts in pyproject.toml)
BENCHES = {"control": control, "loop": loop, "soak": soak, "identify": identify}


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("bench", help="run a benchmark and print one JSON object",
                              description="Benchmarks print one JSON object (timings, bound tightness, ...).")
    sub = p.add_subparsers(dest="bench", required=True, metavar="NAME")
    for name, mod in BENCHES.items():
        bp = sub.add_parser(name, help=mod.__doc__.splitlines()[0], description=mod.__doc__)
        mod.add_arguments(bp)
        bp.add_argument("--json", action="store_true", help="compact one-line JSON (default: indented)")


def run(args) -> int:
    result = BENCHES[args.bench].run(args)
    print(json.dumps(result) if args.json else json.dumps(result, indent=2))
    return 0
