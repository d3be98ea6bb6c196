"""Motion the robot is asked for outside a simulation: the shipped scenario files' trajectories
by name (what the controller service follows and config_api validates), and slowed-down
rest-to-rest moves. Nothing here needs the simulated plant (no MuJoCo)."""
from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np

from shared.core.errors import InputError
from shared.model.robot import Limits, RobotModel, rest_configuration
from shared.runtime.excitation import trajectory_of
from shared.runtime.trajectory import PointToPoint

SCENARIOS_ROOT = Path(__file__).resolve().parents[2] / "deploy" / "scenarios"
# "paper" names the trajectory of the first shipped scenario that runs the active assembly with one of the
# paper's motions (not an identification's excitation), else this one
PAPER_DEFAULT_SCENARIO = "paper-assemblies"
NOT_PAPER_KINDS = frozenset({"excitation"})


# ---------------------------------------------------------------------------------------------
# Scenario files
# ---------------------------------------------------------------------------------------------
def resolve_scenario(ref: str | Path) -> Path:
    """A path, or the name of a shipped scenario (``panda`` -> deploy/scenarios/panda.json)."""
    p = Path(ref)
    if p.exists() or p.suffix == ".json" or "/" in str(ref):
        return p
    return SCENARIOS_ROOT / f"{ref}.json"


def list_scenarios() -> list[str]:
    return sorted(p.stem for p in SCENARIOS_ROOT.glob("*.json"))


# ---------------------------------------------------------------------------------------------
# Named trajectories and moves
# ---------------------------------------------------------------------------------------------
def scenario_trajectories() -> dict[str, tuple[list, dict]]:
    """Scenario name -> (its assembly names, its trajectory spec), for every shipped scenario."""
    named = {}
    for name in list_scenarios():
        try:
            data = json.loads(resolve_scenario(name).read_text())
            named[name] = (list(data.get("assemblies", [])), dict(data["trajectory"]))
        except (OSError, ValueError, KeyError, TypeError) as e:
            warnings.warn(f"scenario {name!r} has no readable trajectory, skipped: {e}", stacklevel=2)
    return named


def paper_scenario(assembly: str, named: dict) -> str | None:
    """The first shipped scenario that runs ``assembly`` with one of the paper's motions, or None."""
    return next((n for n, (assemblies, spec) in named.items()
                 if assembly in assemblies and spec.get("kind") not in NOT_PAPER_KINDS), None)


def named_trajectory(name: str, model: RobotModel, q0: np.ndarray, named: dict):
    """The trajectory of scenario ``name`` started at ``q0`` (eq. 32's q(t0)), within the limits."""
    if name == "paper":
        name = paper_scenario(model.name, named) or PAPER_DEFAULT_SCENARIO
    if name not in named:
        raise InputError("trajectory.name", f"unknown trajectory {name!r}; known: {['paper', *named]}")
    spec = dict(named[name][1])
    spec[{"point_to_point": "q_start", "hold": "q"}.get(spec.get("kind"), "q0")] = [float(x) for x in q0]
    return trajectory_of(spec, model, f"trajectory {name!r}")


def prepare_named(name: str, model: RobotModel, named: dict) -> None:
    """Make what named trajectory ``name`` computes once per model (the excitation's optimised
    coefficients, cached), so that starting it later is cheap; a name that cannot run is ignored here."""
    try:
        named_trajectory(name, model, rest_configuration(model.limits), named)
    except InputError:
        pass


def move_to(q_start: np.ndarray, target, limits: Limits, duration_s: float | None) -> PointToPoint:
    """A rest-to-rest quintic to ``target``; slowed down (a lower fraction of the velocity and
    acceleration limits) to last at least ``duration_s``."""
    move = PointToPoint(q_start, target, limits)
    if duration_s is None or move.duration >= duration_s:
        return move
    lo, hi = 0.0, move.fraction  # the duration decreases with the fraction: bisect for duration_s
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if PointToPoint(q_start, target, limits, mid).duration >= duration_s:
            lo = mid
        else:
            hi = mid
    return PointToPoint(q_start, target, limits, lo) if lo > 0 else move
