"""``mrrctl``: one sub-command per module in this package, each with ``add_parser`` and ``run``."""
from __future__ import annotations

import argparse
import importlib
import sys

from shared.core.errors import InputError

# sub-command name -> module in cli providing add_parser(subparsers) and run(args) -> int
COMMANDS = ["model", "sim", "paper", "up", "deploy", "watch", "api", "bench", "adapter", "record", "controller", "plant", "resume", "view", "identify"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="mrrctl", description=__doc__.splitlines()[0] if __doc__ else None)
    sub = parser.add_subparsers(dest="command", required=True)
    modules = {}
    for name in COMMANDS:
        mod = importlib.import_module(f"cli.{name}")
        mod.add_parser(sub)
        modules[name] = mod
    args = parser.parse_args(argv)
    try:
        return int(modules[args.command].run(args) or 0)
    except InputError as e:
        print(f"mrrctl {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
