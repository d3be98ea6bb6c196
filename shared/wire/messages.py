"""Bus messages: versioned msgpack maps ``{"v": 1, "type": ..., fields}``, built and checked here only.

``encode(msg)`` packs a message dataclass; ``decode(data, MessageClass, dof)`` unpacks and validates
size, well-formedness, version, type, every field's type, array lengths and finiteness, raising
``InputError("message <type>", "<field>: what is wrong")``. A field added later is optional on the wire
(absent: its default), so that version 1 readers and writers still agree; a change they could not read bumps VERSION.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import msgpack
import numpy as np

from shared.core.errors import InputError
from shared.core.ranges import TRAJECTORY_RANGES

VERSION = 1
MAX_BYTES = 64 * 1024
MAX_DEPLOYMENT_BYTES = 1024 * 1024
MAX_STRING = 256
MAX_NESTING = 32
MAX_MODULES = 200  # module IDs in one chain (an assembly's limit)
_LIBRARY_NAME = re.compile(r"[A-Za-z0-9_-]{0,64}")
MODES = ("idle", "hold", "trajectory", "move", "stream", "fault")
TRAJECTORY_KINDS = ("named", "move", "hold")
# what became of a motion request (Diagnostics.motions): "waiting" (accepted: it starts at the next
# state, or at the first one), "started" (its first cycle ran), "refused" (why: the reason),
# "superseded" (another request or deployment took over before it started)
MOTION_STATUSES = ("waiting", "started", "refused", "superseded")
# the plant's command input: "ok" (commands applied), "waiting" (deployed, no command yet: brakes on),
# "safe_stop" (the command watchdog fired: braking; only a fresh deployment or a ResumeRequest leaves it)
PLANT_STATUSES = ("ok", "waiting", "safe_stop")


@dataclass(frozen=True, eq=False)
class JointState:
    seq: int
    time: float
    q: np.ndarray
    qd: np.ndarray
    deployment_id: str = ""  # the deployment whose assembly the plant runs ("" before any)
    status: str = "ok"  # one of PLANT_STATUSES; optional on the wire (absent: "ok")


@dataclass(frozen=True, eq=False)
class TorqueCommand:
    seq: int  # echoes the JointState it answers
    tau: np.ndarray
    deployment_id: str


@dataclass(frozen=True, eq=False)
class ReferenceSetpoint:
    seq: int
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray


@dataclass(frozen=True)
class TrajectoryRequest:
    kind: str  # "named" | "move" | "hold"
    name: str | None = None  # for "named"
    target: list[float] | None = None  # for "move"
    duration_s: float | None = None
    id: str = ""  # the sender's name for it, echoed in Diagnostics.motions (optional on the wire)


@dataclass(frozen=True)
class ResumeRequest:
    """An operator's explicit resume of a plant in its safe state (key ``Keys.resume``)."""

    reason: str = ""  # free text, logged by the plant


@dataclass(frozen=True)
class Diagnostics:
    time: float
    deployment_id: str
    mode: str
    kappa_c: float
    kappa_eff: float
    rho_norm: float
    psd_max: float | None
    error_norm: float
    loop_us_p50: float
    loop_us_p99: float
    missed_deadlines: int
    cycles: int
    dropped: dict[str, int]
    flags: list[str]
    dof: int  # 0 while idle (no deployment)
    q: list[float]  # measured, last cycle ([] while idle)
    q_d: list[float]  # desired, last cycle
    rate_limited: int = 0  # cycles whose command the torque-rate limit changed (optional on the wire)
    # the ultimate bound on ||xi|| at the last cycle (docs/guarantee.md); NaN where its premise failed there,
    # sent by leaving the field out (optional on the wire: a v1 reader takes 0.0, this one NaN)
    xi_bound: float = 0.0
    # how often each flag was raised since the controller started (optional on the wire: {}); ``flags`` lists
    # those raised since its previous sample, so a lost sample loses them there but not here (``flags_raised``)
    flag_counts: dict[str, int] = field(default_factory=dict)
    # the latest motion requests that carried an id, oldest first: {"id", "status" (MOTION_STATUSES), "reason"}
    # (optional on the wire: [])
    motions: list[dict[str, str]] = field(default_factory=list)


def motion_outcome(msg: Diagnostics, request_id: str) -> tuple[str, str] | None:
    """(status, reason) of the motion request ``request_id`` as ``msg`` reports it, or None."""
    return next(((m["status"], m["reason"]) for m in reversed(msg.motions) if m["id"] == request_id), None)


def flags_raised(before: Diagnostics | None, after: Diagnostics) -> dict[str, int]:
    """How often each flag was raised between two diagnostics samples of one controller, from their
    ``flag_counts`` (whatever samples in between were lost); a count below the earlier one: the controller
    restarted (counting from 0). With no earlier sample: the flags ``after`` lists, once each."""
    if before is None:
        return dict.fromkeys(after.flags, 1)
    was = before.flag_counts
    raised = {name: n - was.get(name, 0) if n >= was.get(name, 0) else n for name, n in after.flag_counts.items()}
    return {name: k for name, k in raised.items() if k}


@dataclass(frozen=True)
class DeploymentMsg:
    id: str
    assembly: dict  # Assembly.to_dict()
    settings: dict  # ControlSettings fields
    plant: dict = field(default_factory=dict)  # PlantSpec fields, {} for the plant's defaults
    created: float = 0.0
    uncertainty: dict | None = None  # an uncertainty side file replacing the library's (optional on the wire)
    design: dict | None = None  # the controller design made once by the publisher (shared.runtime.deployment; optional)


@dataclass(frozen=True)
class Topology:
    """The chain a plant detects (key ``Keys.topology``): its module IDs in order, base first, and their
    library; ``seq`` counts the plant's detections (from 1), ``time`` is when (Unix time, s)."""

    seq: int
    time: float
    library: str
    modules: list[str]
    source: str = ""  # which adapter detected it (plant_sim, franka, ros2); optional on the wire


@dataclass(frozen=True)
class ReconfigureRequest:
    """Swap a simulated plant's chain (key ``Keys.reconfigure``, ``mrrctl plant reconfigure``)."""

    modules: list[str]
    library: str = ""  # "": the library of the chain it replaces


class _Bad(Exception):
    """A field check failed: (field path, reason); turned into an InputError by decode."""


# ---------------------------------------------------------------------------------------------
# Field checkers: (value, path) -> converted value, or raise _Bad(path, reason)
# ---------------------------------------------------------------------------------------------
def _is_number(v) -> bool:
    return (type(v) is float or type(v) is int) and math.isfinite(v)


def _count(v, path):
    if type(v) is not int or not 0 <= v < 2 ** 63:
        raise _Bad(path, f"must be a non-negative integer, got {v!r}")
    return v


def _joint_count(v, path):
    if type(v) is not int or not 0 <= v <= 1024:
        raise _Bad(path, f"must be an integer in 0..1024, got {v!r}")
    return v


def _float(v, path):
    if type(v) is not float and type(v) is not int:
        raise _Bad(path, f"must be a number, got {type(v).__name__}")
    if not math.isfinite(v):
        raise _Bad(path, f"must be finite, got {v!r}")
    return float(v)


def _str(v, path):
    if type(v) is not str:
        raise _Bad(path, f"must be a string, got {type(v).__name__}")
    if len(v) > MAX_STRING:
        raise _Bad(path, f"longer than {MAX_STRING} characters")
    return v


_NUMBER_TYPES = frozenset((float, int))


def _floats(v, path, allow_empty=False) -> list[float]:
    if type(v) is not list or not (v or allow_empty):
        raise _Bad(path, f"must be a non-empty list of numbers, got {type(v).__name__}")
    _check_numbers(v, path)
    return [float(x) for x in v]


def _check_numbers(v: list, path) -> None:
    """Every entry a finite int or float (the fast check first: the state decode is on the hot path)."""
    if set(map(type, v)) <= _NUMBER_TYPES and all(map(math.isfinite, v)):
        return
    for k, x in enumerate(v):
        if not _is_number(x):
            raise _Bad(f"{path}[{k}]", f"must be a finite number, got {x!r}")


def _joint_values(v, path) -> list[float]:
    return _floats(v, path, allow_empty=True)


def _array(v, path) -> np.ndarray:
    if type(v) is not list or not v:
        raise _Bad(path, f"must be a non-empty list of numbers, got {type(v).__name__}")
    _check_numbers(v, path)
    a = np.array(v, dtype=float)
    a.flags.writeable = False
    return a


def _strings(v, path) -> list[str]:
    if type(v) is not list:
        raise _Bad(path, f"must be a list of strings, got {type(v).__name__}")
    return [_str(x, f"{path}[{k}]") for k, x in enumerate(v)]


def _counts(v, path) -> dict[str, int]:
    if type(v) is not dict:
        raise _Bad(path, f"must be a map of name -> count, got {type(v).__name__}")
    return {_str(k, f"{path} key"): _count(x, f"{path}.{k}") for k, x in v.items()}


def _tree(v, path, depth=0):
    """A nested map of plain data (assembly, settings, plant spec): str keys, finite floats."""
    if depth > MAX_NESTING:
        raise _Bad(path, f"nested deeper than {MAX_NESTING} levels")
    if type(v) is dict:
        for k, x in v.items():
            if type(k) is not str:
                raise _Bad(path, f"map key {k!r} is not a string")
            _tree(x, f"{path}.{k}", depth + 1)
    elif type(v) is list:
        for k, x in enumerate(v):
            _tree(x, f"{path}[{k}]", depth + 1)
    elif type(v) is float and not math.isfinite(v):
        raise _Bad(path, f"must be finite, got {v!r}")
    elif v is not None and type(v) not in (str, int, float, bool):
        raise _Bad(path, f"unsupported value of type {type(v).__name__}")
    return v


def _map(v, path) -> dict:
    if type(v) is not dict:
        raise _Bad(path, f"must be a map, got {type(v).__name__}")
    return _tree(v, path)


def _optional(check):
    def optional(v, path):
        return None if v is None else check(v, path)
    optional.accepts_none = True
    return optional


def _defaulted(check, default):
    """A field that may be absent on the wire (added after v1 without breaking it): absent -> ``default``
    (a value, or a factory of a fresh one for a mutable default)."""
    def defaulted(v, path):
        return check(v, path)
    defaulted.default = default  # decode fills it in for an absent field
    defaulted.accepts_none = getattr(check, "accepts_none", False)
    return defaulted


MAX_MOTIONS = 8  # motion requests a Diagnostics message reports


def _motions(v, path) -> list[dict[str, str]]:
    if type(v) is not list or len(v) > MAX_MOTIONS:
        raise _Bad(path, f"must be a list of at most {MAX_MOTIONS} motion reports")
    out = []
    for k, entry in enumerate(v):
        if type(entry) is not dict or set(entry) != {"id", "status", "reason"}:
            raise _Bad(f"{path}[{k}]", "must be a map of id, status and reason")
        report = {name: _str(entry[name], f"{path}[{k}].{name}") for name in ("id", "status", "reason")}
        if report["status"] not in MOTION_STATUSES:
            raise _Bad(f"{path}[{k}].status", f"{report['status']!r} is not one of {list(MOTION_STATUSES)}")
        out.append(report)
    return out


def _module_ids(v, path) -> list[str]:
    if type(v) is not list or not 0 < len(v) <= MAX_MODULES:
        got = f"{len(v)} entries" if type(v) is list else type(v).__name__
        raise _Bad(path, f"must be a list of 1 to {MAX_MODULES} module IDs, got {got}")
    ids = _strings(v, path)
    for k, m in enumerate(ids):
        if not m:
            raise _Bad(f"{path}[{k}]", "must not be empty")
    return ids


def _library_name(v, path):
    """A library by name (deploy/libraries/<name>), never a path: "" or 1-64 of A-Z a-z 0-9 _ -."""
    if type(v) is not str or not _LIBRARY_NAME.fullmatch(v):
        raise _Bad(path, f"must be a library name of at most 64 characters from A-Z a-z 0-9 _ -, got {v!r}"
                   [:MAX_STRING])
    return v


def _plant_status(v, path):
    if type(v) is not str or v not in PLANT_STATUSES:
        raise _Bad(path, f"{v!r} is not one of {list(PLANT_STATUSES)}")
    return v


# ---------------------------------------------------------------------------------------------
# Cross-field checks
# ---------------------------------------------------------------------------------------------
def _check_trajectory(v: dict):
    kind = v["kind"]
    if kind not in TRAJECTORY_KINDS:
        raise _Bad("kind", f"{kind!r} is not one of {list(TRAJECTORY_KINDS)}")
    if kind == "named" and not v["name"]:
        raise _Bad("name", "required for kind 'named'")
    if kind == "move" and v["target"] is None:
        raise _Bad("target", "required for kind 'move'")
    try:  # the ranges of shared.core.ranges, as the API checks them
        if v["duration_s"] is not None:
            TRAJECTORY_RANGES["duration_s"].check(v["duration_s"], "duration_s")
        for k, q in enumerate(v["target"] or ()):
            TRAJECTORY_RANGES["target"].check(q, f"target[{k}]")
    except InputError as e:
        raise _Bad(e.where, e.reason) from None


def _check_diagnostics(v: dict):
    if v["mode"] not in MODES:
        raise _Bad("mode", f"{v['mode']!r} is not one of {list(MODES)}")
    for name in ("q", "q_d"):  # empty before the first cycle of a deployment
        if v[name] and len(v[name]) != v["dof"]:
            raise _Bad(name, f"length {len(v[name])} does not match dof = {v['dof']}")


def _check_topology(v: dict):
    if not v["library"]:
        raise _Bad("library", "must not be empty")
    if v["time"] <= 0:
        raise _Bad("time", f"must be a positive Unix time, got {v['time']!r}")


def _check_deployment(v: dict):
    if not v["id"]:
        raise _Bad("id", "must not be empty")


@dataclass(frozen=True)
class _Spec:
    type: str
    fields: tuple  # ((name, checker), ...) in dataclass order
    arrays: tuple[str, ...]  # joint-space fields whose lengths must agree (and equal dof)
    max_bytes: int = MAX_BYTES
    check: object = None
    known: frozenset = frozenset()  # the field names plus "v" and "type" (filled in below)

    def __post_init__(self):
        object.__setattr__(self, "known", frozenset({name for name, _ in self.fields} | {"v", "type"}))


_SPECS = {
    JointState: _Spec("joint_state", (("seq", _count), ("time", _float), ("q", _array), ("qd", _array),
                                      ("deployment_id", _str), ("status", _defaulted(_plant_status, "ok"))),
                      ("q", "qd")),
    TorqueCommand: _Spec("torque_command", (("seq", _count), ("tau", _array), ("deployment_id", _str)),
                         ("tau",)),
    ReferenceSetpoint: _Spec("reference_setpoint", (("seq", _count), ("q", _array), ("qd", _array),
                                                    ("qdd", _array)), ("q", "qd", "qdd")),
    TrajectoryRequest: _Spec("trajectory_request", (("kind", _str), ("name", _optional(_str)),
                                                    ("target", _optional(_floats)),
                                                    ("duration_s", _optional(_float)),
                                                    ("id", _defaulted(_str, ""))),
                             ("target",), check=_check_trajectory),
    Diagnostics: _Spec("diagnostics", (
        ("time", _float), ("deployment_id", _str), ("mode", _str), ("kappa_c", _float), ("kappa_eff", _float),
        ("rho_norm", _float), ("psd_max", _optional(_float)), ("error_norm", _float), ("loop_us_p50", _float),
        ("loop_us_p99", _float), ("missed_deadlines", _count), ("cycles", _count), ("dropped", _counts),
        ("flags", _strings), ("dof", _joint_count), ("q", _joint_values), ("q_d", _joint_values),
        ("rate_limited", _defaulted(_count, 0)), ("xi_bound", _defaulted(_float, math.nan)),
        ("flag_counts", _defaulted(_counts, dict)), ("motions", _defaulted(_motions, list))), ("q", "q_d"),
        check=_check_diagnostics),
    ResumeRequest: _Spec("resume_request", (("reason", _defaulted(_str, "")),), ()),
    Topology: _Spec("topology", (("seq", _count), ("time", _float), ("library", _library_name),
                                 ("modules", _module_ids), ("source", _defaulted(_str, ""))), (),
                    check=_check_topology),
    ReconfigureRequest: _Spec("reconfigure_request", (("modules", _module_ids),
                                                      ("library", _defaulted(_library_name, ""))), ()),
    DeploymentMsg: _Spec("deployment", (("id", _str), ("assembly", _map), ("settings", _map), ("plant", _map),
                                        ("created", _float), ("uncertainty", _defaulted(_optional(_map), None)),
                                        ("design", _defaulted(_optional(_map), None))),
                         (), MAX_DEPLOYMENT_BYTES, _check_deployment),
}


def _spec(cls) -> _Spec:
    try:
        return _SPECS[cls]
    except (KeyError, TypeError):
        raise InputError("messages", f"{cls!r} is not a message class; known: "
                                     f"{[c.__name__ for c in _SPECS]}") from None


def _plain(value):
    """msgpack fallback for numpy values."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"cannot encode {type(value).__name__}")


def _absent_is_void(check) -> bool:
    """Whether an absent field reads as NaN (a void number: Diagnostics.xi_bound)."""
    default = getattr(check, "default", None)
    return type(default) is float and default != default


def encode(msg) -> bytes:
    """The msgpack bytes of a message dataclass."""
    spec = _spec(type(msg))
    data = {"v": VERSION, "type": spec.type}
    for name, check in spec.fields:
        value = getattr(msg, name)
        if type(value) is float and value != value and _absent_is_void(check):
            continue  # void (NaN): left out, the reader's default
        data[name] = value
    payload = msgpack.packb(data, default=_plain, use_bin_type=True)
    if len(payload) > spec.max_bytes:
        raise InputError(f"message {spec.type}", f"encoded size {len(payload)} bytes exceeds the "
                                                 f"{spec.max_bytes}-byte limit")
    return payload


def decode(data: bytes, expected: type, dof: int | None = None):
    """The validated message of class ``expected`` in ``data``; joint arrays must have ``dof`` entries."""
    spec = _spec(expected)
    where = f"message {spec.type}"
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise InputError(where, f"payload: must be bytes, got {type(data).__name__}")
    if len(data) > spec.max_bytes:
        raise InputError(where, f"payload: {len(data)} bytes exceeds the {spec.max_bytes}-byte limit")
    try:
        raw = msgpack.unpackb(data, raw=False, use_list=True, strict_map_key=True)
    except Exception as e:  # msgpack raises several types (ExtraData, FormatError, StackError, ValueError...)
        detail = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
        raise InputError(where, f"payload: not well-formed msgpack ({detail})") from None
    if type(raw) is not dict:
        raise InputError(where, f"payload: must be a msgpack map, got {type(raw).__name__}")
    if raw.get("v") != VERSION or type(raw.get("v")) is not int:
        raise InputError(where, f"v: version {raw.get('v')!r} is not supported (expected {VERSION})")
    if raw.get("type") != spec.type:
        raise InputError(where, f"type: got {raw.get('type')!r}, expected {spec.type!r}")
    if not spec.known.issuperset(raw):
        unknown = next(k for k in raw if k not in spec.known)
        raise InputError(where, f"{unknown}: unknown field (known: {sorted(spec.known - {'v', 'type'})})")
    values = {}
    try:
        for name, check in spec.fields:
            if name not in raw and hasattr(check, "default"):
                values[name] = check.default() if callable(check.default) else check.default
                continue
            value = raw.get(name)
            if value is None and not getattr(check, "accepts_none", False):
                raise _Bad(name, "missing" if name not in raw else "must not be nil")
            values[name] = check(value, name)
        first = None
        for name in spec.arrays:
            if values[name] is None:
                continue
            n = len(values[name])
            if dof is not None and n != dof:
                raise _Bad(name, f"length {n} does not match the robot's {dof} joints")
            if first is not None and n != first[1]:
                raise _Bad(name, f"length {n} differs from {first[0]} ({first[1]})")
            first = first or (name, n)
        if spec.check is not None:
            spec.check(values)
    except _Bad as bad:
        path, reason = bad.args
        raise InputError(where, f"{path}: {reason}") from None
    return expected(**values)
