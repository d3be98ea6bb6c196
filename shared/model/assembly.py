"""An assembly: which modules, in which order, from which library, where the base stands."""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from shared.core.errors import InputError
from shared.core.validation import check_pose

ASSEMBLIES_ROOT = Path(__file__).resolve().parents[2] / "deploy" / "assemblies"
_KEYS = {"name", "library", "modules", "base_pose", "gravity", "description"}


@dataclass(frozen=True, eq=False)
class Assembly:
    name: str
    library: str
    modules: tuple[str, ...]
    base_pose: np.ndarray = field(default_factory=lambda: np.eye(4))
    gravity: np.ndarray | None = None  # None: the library's gravity
    source_dir: Path | None = None  # where a relative library path is resolved

    def to_dict(self) -> dict:
        d = {"name": self.name, "library": self.library, "modules": list(self.modules),
             "base_pose": self.base_pose.tolist()}
        if self.gravity is not None:
            d["gravity"] = self.gravity.tolist()
        return d


def assembly_from_dict(data, source_dir: Path | None = None) -> Assembly:
    if not isinstance(data, dict):
        raise InputError("assembly", "must be a JSON object")
    extra = set(data) - _KEYS
    if extra:
        raise InputError("assembly", f"unknown field(s) {sorted(extra)}; allowed: {sorted(_KEYS)}")
    for key in ("name", "library", "modules"):
        if key not in data:
            raise InputError(f"assembly.{key}", "missing")
    name, library, modules = data["name"], data["library"], data["modules"]
    if not isinstance(name, str) or not name or len(name) > 200:
        raise InputError("assembly.name", "must be a non-empty string of at most 200 characters")
    if not isinstance(library, str) or not library:
        raise InputError("assembly.library", "must be a library name or path")
    if not isinstance(modules, list) or not modules or len(modules) > 200:
        raise InputError("assembly.modules", "must be a non-empty list of at most 200 module IDs")
    ids = []
    for k, m in enumerate(modules):
        if isinstance(m, bool) or not isinstance(m, (str, int)):
            raise InputError(f"assembly.modules[{k}]", f"module ID must be a string, got {m!r}")
        ids.append(str(m))
    base = check_pose(data.get("base_pose", np.eye(4)), "assembly.base_pose")
    gravity = data.get("gravity")
    if gravity is not None:
        if not (isinstance(gravity, list) and len(gravity) == 3 and all(
                isinstance(g, (int, float)) and not isinstance(g, bool) and math.isfinite(g) for g in gravity)):
            raise InputError("assembly.gravity", "must be a list of 3 finite numbers (m/s^2)")
        gravity = np.asarray(gravity, dtype=float)
    return Assembly(name, library, tuple(ids), base, gravity, source_dir)


def resolve_assembly(ref: str | Path) -> Path:
    """A path, or the name of a shipped assembly (``paper-5`` -> deploy/assemblies/paper-5.json)."""
    p = Path(ref)
    if p.exists() or p.suffix == ".json" or "/" in str(ref):
        return p
    return ASSEMBLIES_ROOT / f"{ref}.json"


def load_assembly(ref: str | Path) -> Assembly:
    path = resolve_assembly(ref)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError("assembly", f"file not found: {path}") from None
    except json.JSONDecodeError as e:
        raise InputError("assembly", f"{path.name} is not valid JSON: {e}") from None
    return assembly_from_dict(data, path.resolve().parent)
