"""Timor interoperability: an mrrctl assembly as Timor's serialized ``ModuleAssembly``
(``moduleSet``, ``moduleOrder``, ``moduleConnection``, ``baseConnection``, ``basePose``) and back."""
from __future__ import annotations

import numpy as np

from shared.core.errors import InputError
from shared.model.assembly import Assembly, assembly_from_dict
from shared.model.library import ModuleLibrary
from shared.model.library_loader import load_library
from shared.model.robot import connect_modules


def to_timor_assembly(assembly: Assembly, library: ModuleLibrary | None = None) -> dict:
    """Timor's assembly JSON for a serial mrrctl assembly. Connections are (new module index,
    its connector, existing module index, its connector), as Timor's ``ModuleAssembly.add``."""
    library = library or load_library(assembly.library, assembly.source_dir)
    placed = connect_modules(assembly, library)
    connections = [[k, placed[k].entry.id, k - 1, placed[k - 1].distal.id] for k in range(1, len(placed))]
    return {"moduleSet": library.name, "moduleOrder": list(assembly.modules),
            "moduleConnection": connections, "baseConnection": [[0, placed[0].entry.id, 0]],
            "basePose": [assembly.base_pose.tolist()]}


def from_timor_assembly(data: dict, name: str, library_ref: str | None = None) -> Assembly:
    """An mrrctl assembly from Timor's assembly JSON; only serial chains in module order are
    accepted, and the stated connections must be the ones mrrctl would make."""
    where = "timor assembly"
    if not isinstance(data, dict) or "moduleOrder" not in data:
        raise InputError(where, "missing moduleOrder")
    library_ref = library_ref or str(data.get("moduleSet", "")).lower()
    pose = data.get("basePose", [np.eye(4).tolist()])
    if not isinstance(pose, list) or len(pose) != 1:
        raise InputError(f"{where}.basePose", "must hold exactly one 4x4 pose (single base)")
    assembly = assembly_from_dict({"name": name, "library": library_ref,
                                   "modules": [str(m) for m in data["moduleOrder"]], "base_pose": pose[0]})
    if "moduleConnection" in data:
        def undirected(c):
            return tuple(sorted([(int(c[0]), str(c[1])), (int(c[2]), str(c[3]))]))
        try:
            given = sorted(undirected(c) for c in data["moduleConnection"])
        except (TypeError, ValueError, IndexError):
            raise InputError(f"{where}.moduleConnection", "entries must be [index, connector, index, connector]") from None
        expected = to_timor_assembly(assembly)["moduleConnection"]
        if given != sorted(undirected(c) for c in expected):
            raise InputError(f"{where}.moduleConnection", f"not the serial chain of moduleOrder: expected "
                                                          f"{expected}, got {given}")
    return assembly
