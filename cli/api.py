"""``mrrctl api --robot NAME [--host H] [--port N] [--db PATH] [--zenoh CONFIG]``: run the config_api
service (the same as ``python -m services.config_api``)."""
from __future__ import annotations

import argparse
from typing import NoReturn

from services.bus import end_process
from services.config_api.__main__ import add_arguments, serve


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("api", help="run the config_api HTTP service", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)


def run(args: argparse.Namespace) -> NoReturn:
    end_process(serve(args))  # like the other services: no interpreter finalisation after the session
