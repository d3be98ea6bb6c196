"""``mrrctl controller --robot NAME``: the controller service (same as ``python -m services.controller``)."""
from __future__ import annotations

from services.controller import loop


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("controller", help="run the controller service on the bus",
                              description=loop.__doc__.splitlines()[0])
    loop.add_arguments(p)


def run(args) -> int:
    return loop.run(args)
