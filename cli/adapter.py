"""``mrrctl adapter ros2|franka ...``: run a real robot as the plant on the bus (the same as
``python -m services.adapters.ros2`` / ``python -m services.adapters.franka``; docs/plant-contract.md)."""
from __future__ import annotations

import argparse
import importlib

ADAPTERS = {"ros2": "a ros2_control robot through the Zenoh-ROS 2 bridge",
            "franka": "a Franka arm through pylibfranka (1 kHz torque control)"}


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("adapter", help="run a real-robot adapter as the plant on the bus", description=__doc__)
    kinds = p.add_subparsers(dest="adapter", required=True)
    for name, help_text in ADAPTERS.items():
        module = importlib.import_module(f"services.adapters.{name}")
        module.add_arguments(kinds.add_parser(name, help=help_text, description=module.__doc__.splitlines()[0]))


def run(args: argparse.Namespace) -> int:
    return importlib.import_module(f"services.adapters.{args.adapter}").run(args)
