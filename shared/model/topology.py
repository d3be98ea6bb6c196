"""Topology discovery, the pure part: the chain a plant detects (``messages.Topology``) as an assembly.

A new chain keeps the mounting of the one it replaces (base pose and gravity: the modules change, not
where the robot stands). It is named after the shipped assembly of the same chain, if there is one.
What config_api does with a topology is its policy: ``auto`` (deploy it), ``confirm`` (keep it
pending until accepted) or ``off`` (only show it).
"""
from __future__ import annotations

import json

from shared.core.errors import InputError
from shared.model.assembly import ASSEMBLIES_ROOT

POLICIES = ("auto", "confirm", "off")
DEFAULT_POLICY = "confirm"


def check_policy(policy, where: str = "policy") -> str:
    if policy not in POLICIES:
        raise InputError(where, f"{policy!r} is not one of {list(POLICIES)}")
    return policy


def chain_of(assembly: dict) -> tuple[str, tuple[str, ...]]:
    """(library, module IDs) of an assembly dict: what a topology is compared by."""
    return assembly["library"], tuple(str(m) for m in assembly["modules"])


def shipped_name(library: str, modules) -> str | None:
    """The name of the shipped assembly (deploy/assemblies) of exactly this chain, if any."""
    for path in sorted(ASSEMBLIES_ROOT.glob("*.json")):
        data = json.loads(path.read_text())
        if chain_of(data) == (library, tuple(modules)):
            return data["name"]
    return None


def remounted(mounted: dict | None, library: str, modules, name: str) -> dict:
    """The assembly dict of the chain ``library``/``modules``, mounted as ``mounted`` (base pose and
    gravity of the assembly it replaces; None: the defaults), named after the shipped assembly of the
    same chain, else ``name``."""
    body = {"name": shipped_name(library, modules) or name, "library": library, "modules": list(modules)}
    for key in ("base_pose", "gravity"):
        if mounted is not None and mounted.get(key) is not None:
            body[key] = mounted[key]
    return body
