"""Reading a module library from disk: a library folder (``library.json`` descriptor naming the
format, data file, uncertainty side file and gravity) or a bare Timor ``modules.json``, dispatched
to the parser of its format (Timor and DH in shared.model.library, URDF in shared.model.urdf_library)."""
from __future__ import annotations

import json
import warnings
from pathlib import Path

from shared.core.errors import InputError
from shared.core.validation import check_keys
from shared.model.library import ModuleLibrary, UncertaintySpec, make_library, parse_dh, parse_timor, resolve_library
from shared.model.urdf_library import parse_urdf


def _read_json(path: Path, where: str):
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(where, f"file not found: {path}") from None
    except json.JSONDecodeError as e:
        raise InputError(where, f"{path.name} is not valid JSON: {e}") from None


def load_library(ref: str | Path, relative_to: Path | None = None) -> ModuleLibrary:
    """Load a library folder (``library.json`` descriptor) or a bare Timor ``modules.json``."""
    path = resolve_library(str(ref), relative_to)
    where = f"library {str(ref)!r}"
    if path.is_dir():
        desc = _read_json(path / "library.json", where)
        check_keys(desc, {"name", "format", "file", "uncertainty", "gravity", "description", "licence",
                          "locked_joints", "tip_link"}, where)
        data_path = path / desc.get("file", "modules.json")
        fmt = desc.get("format", "timor")
        unc_path = path / desc["uncertainty"] if "uncertainty" in desc else None
        name = desc.get("name", path.name)
        gravity = desc.get("gravity")
        if fmt != "urdf" and ({"locked_joints", "tip_link"} & set(desc)):
            raise InputError(where, "locked_joints and tip_link apply to the 'urdf' format only")
    else:
        desc, data_path, fmt, name, gravity = {}, path, "timor", path.stem, None
        unc_path = path.parent / "uncertainty.json"
        unc_path = unc_path if unc_path.exists() else None
    if fmt == "timor":
        modules = parse_timor(_read_json(data_path, where), where)
    elif fmt == "dh":
        data = _read_json(data_path, where)
        modules = parse_dh(data, name)
        if gravity is None and "gravity" in data:
            gravity = [0.0, 0.0, -float(data["gravity"])]
    elif fmt == "urdf":
        try:
            text = data_path.read_text()
        except OSError as e:
            raise InputError(where, f"cannot read {data_path}: {e.strerror}") from None
        tip = desc.get("tip_link")
        if tip is not None and not isinstance(tip, str):
            raise InputError(f"{where}.tip_link", f"must be a link name, got {tip!r}")
        chain = parse_urdf(text, name, desc.get("locked_joints"), tip)  # its faults name library.json's fields
        modules = chain.modules
        gravity = gravity if gravity is not None else chain.gravity
    else:
        raise InputError(f"{where}.format", f"unknown library format {fmt!r}; known: 'timor', 'dh', 'urdf'")
    if unc_path is None:
        warnings.warn(f"{where}: no uncertainty side file, all parameters taken as exact", stacklevel=2)
        spec = UncertaintySpec()
    else:
        spec = UncertaintySpec.from_dict(_read_json(unc_path, where), f"{where} {unc_path.name}")
    return make_library(name, modules, spec, gravity)
