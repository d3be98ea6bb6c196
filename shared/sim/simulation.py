"""The paper's experiments offline (Sec. IV and V): one process, the MuJoCo plant and the deployed
control path (the control cycle and the plant's command gate, as on the bus) at the control rate;
scenario files and metrics.
"""
from __future__ import annotations

import collections
import json
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np

from shared.control.bounds import make_bound
from shared.control.controller import CONTROLLERS, ControlSettings, make_deployment
from shared.control.tuner import psd_noise_level
from shared.core.errors import InputError
from shared.core.validation import check_keys, number
from shared.model.assembly import Assembly, load_assembly
from shared.model.library import ModuleLibrary, UncertaintySpec, make_library
from shared.model.library_loader import load_library
from shared.model.plant_spec import PlantSpec
from shared.model.robot import RobotModel, build_model
from shared.runtime.cycle import ControlCycle, prepare
from shared.runtime.deployment import local_spec
from shared.runtime.excitation import trajectory_of
from shared.runtime.motion import list_scenarios, resolve_scenario
from shared.runtime.safety import CommandGate, plant_deployment
from shared.runtime.trajectory import Trajectory
from shared.sim.plant import Plant
from shared.wire.messages import JointState

# psd_in_band_fraction counts tuner updates after this settling time (kappa_C starts low on purpose)
PSD_SETTLING_S = 5.0
# recovery after the disturbance step: the rest of the run (at least 1 s of it) back within this
# factor of the RMS error over the 5 s before the step
RECOVERY_MIN_TAIL_S = 1.0
RECOVERY_FACTOR = 1.5
PRE_DISTURBANCE_S = 5.0
MAX_DELAY_CYCLES = 10
RHO_SCALE = 10.0  # paper Fig. 9: 1 + ||rho_x10|| for the model errors increased 10 times


@dataclass(frozen=True, eq=False)
class SimulationResult:
    """Time series of one run, sampled at the control rate (k samples, n joints), and the tuner's
    updates (m of them). ``e = q_d - q_true`` uses the true (noise-free) joint positions."""

    assembly: str
    controller: str
    joint_names: tuple[str, ...]
    rate_hz: float
    delay_cycles: int  # a command was applied this many cycles after its state
    t: np.ndarray  # (k,) s
    q_true: np.ndarray  # (k, n)
    q_d: np.ndarray  # (k, n)
    e: np.ndarray  # (k, n)
    tau: np.ndarray  # (k, n) torque the plant applied
    tau_robust: np.ndarray  # (k, n) robust torque applied (u_r less what saturation and the rate limit cut)
    kappa_c: np.ndarray  # (k,)
    kappa_eff: np.ndarray  # (k,)
    rho_norm: np.ndarray  # (k,)
    saturated: np.ndarray  # (k,) bool: the controller clipped the torque
    rate_limited: np.ndarray  # (k,) bool: the torque-rate limit changed the command
    tuner_t: np.ndarray  # (m,) s, time of each tuner update
    psd_max: np.ndarray  # (m,) max_j PSD_m of that update's batch
    psd_band: tuple[float, float] | None  # (PSD_min, PSD_max) of eq. 30, None without a tuner
    psd_cutoff_hz: float
    disturbance_start_s: float
    wall_s: float  # wall time of the loop (the deployment's design time excluded)
    # eq. 22 check (robust runs): ||xi|| with the controller's integral and the true e, de; its bound
    xi_norm: np.ndarray | None = None  # (k,)
    # (k,) the ultimate bound of that cycle; NaN where its premise failed (saturated, rate-limited, a payload or a
    # disturbance beyond disturbance_bound, the measurement noise outside the band)
    xi_bound: np.ndarray | None = None
    rho10_norm: np.ndarray | None = None  # (k,) ||rho|| for the model errors x10 (paper Fig. 9), same states

    @property
    def duration_s(self) -> float:
        return self.t.size / self.rate_hz

    @property
    def error_norm(self) -> np.ndarray:
        return np.linalg.norm(self.e, axis=1)


def run(assembly: Assembly, plant_spec: PlantSpec, settings: ControlSettings, trajectory: Trajectory,
        duration_s: float, controller_kind: str, *, library: ModuleLibrary | None = None, delay_cycles: int = 0,
        progress: Callable[[float], None] | None = None) -> SimulationResult:
    """Simulate ``duration_s`` seconds of ``controller_kind`` on the plant, starting at rest at the
    trajectory's start, through the deployed path: the control cycle (``shared.runtime.cycle``, with the
    torque-rate limit) and the plant's command gate (``shared.runtime.safety``), each command applied
    ``delay_cycles`` periods after its state (0: at once, as the paper simulated; before the first
    command the gate's hold torque). ``progress`` (optional) is called with the simulated seconds
    done, ~1 Hz."""
    if controller_kind not in CONTROLLERS:
        raise InputError("simulation.controller", f"must be one of {list(CONTROLLERS)}, got {controller_kind!r}")
    if number(duration_s, "simulation.duration_s") <= 0:
        raise InputError("simulation.duration_s", f"must be positive, got {duration_s!r}")
    if isinstance(delay_cycles, bool) or not isinstance(delay_cycles, int) or not 0 <= delay_cycles <= MAX_DELAY_CYCLES:
        raise InputError("simulation.delay_cycles", f"must be an integer in 0..{MAX_DELAY_CYCLES}, got {delay_cycles!r}")
    if settings.rate_hz != plant_spec.rate_hz:
        raise InputError("control.rate_hz", f"{settings.rate_hz} Hz differs from plant.rate_hz "
                                            f"{plant_spec.rate_hz} Hz")
    library = load_library(assembly.library, assembly.source_dir) if library is None else library
    settings = replace(settings, controller=controller_kind)
    spec = local_spec(f"{assembly.name}/{controller_kind}", assembly, settings, plant_spec, library)
    model = spec.model
    if trajectory.dof != model.dof:
        raise InputError("trajectory", f"has {trajectory.dof} joints, the assembly {assembly.name!r} has {model.dof}")
    cycle = ControlCycle({}, "lockstep")  # sim time: no deadlines to miss
    cycle.deploy(prepare(spec, make_deployment(model, settings, spec.id)))
    cycle.follow(trajectory)
    robust = controller_kind == "robust"
    bound10 = make_bound(scaled_uncertainty(assembly, library, RHO_SCALE), settings.bound_method,
                         settings.disturbance_bound, settings.velocity_noise_sigmas * settings.sigma_qd) if robust else None
    gate = CommandGate(plant_spec.watchdog_periods)
    gate.deploy(plant_deployment(spec))
    plant = Plant(assembly, plant_spec, library)
    rate = settings.rate_hz
    steps = int(round(duration_s * rate))
    payload = plant_spec.payload_kg > 0.0
    disturbance_start = plant_spec.disturbance_start_s if plant_spec.disturbance_nm else math.inf
    disturbance_over = bool(plant_spec.disturbance_nm) and bool(np.any(
        np.abs(plant_spec.disturbance_nm) > np.broadcast_to(np.asarray(settings.disturbance_bound, float), (model.dof,))))
    band_q = settings.velocity_noise_sigmas * settings.sigma_q
    band_qd = settings.velocity_noise_sigmas * settings.sigma_qd
    plant.reset(trajectory.sample(0.0).q)
    n = model.dof
    q_true, q_d = np.empty((steps, n)), np.empty((steps, n))
    tau, tau_r = np.empty((steps, n)), np.empty((steps, n))
    kappa_c, kappa_eff, rho = np.empty(steps), np.empty(steps), np.empty(steps)
    saturated, rate_limited = np.empty(steps, bool), np.empty(steps, bool)
    xi_norm, xi_bound, rho10 = np.zeros(steps), np.zeros(steps), np.zeros(steps)
    qd_true = np.empty((steps, n))
    tuner_t, psd = [], []
    last_psd = None
    in_flight = collections.deque()  # commands on their way to the plant
    report_every = max(int(rate), 1)
    start = time.perf_counter()
    for k in range(steps):
        q_true[k], qd_true[k] = plant.true_state()
        q, qd = plant.measure()
        gate.state_published(k + 1)
        state = JointState(k + 1, plant.time, q, qd, gate.echo_id, gate.status)
        in_flight.append(cycle.on_state(state, plant.time))
        if len(in_flight) > delay_cycles and (command := in_flight.popleft()) is not None:
            gate.offer(command)
        applied = gate.torque()
        plant.step(gate.hold_torque(q, qd) if applied is None else applied)
        step = cycle.step
        if step is None:
            raise RuntimeError(f"the control cycle gave no command at step {k}: {cycle.notes}")
        d = step.diagnostics
        tau[k], tau_r[k], q_d[k] = plant.applied_torque, step.tau_robust, cycle.q_d
        kappa_c[k], kappa_eff[k], rho[k] = d.kappa_c, d.kappa_eff, d.rho_norm
        if robust and "nonfinite_input" not in d.flags:
            ctl = cycle.active.controller
            # the bound's premise beyond what the controller sees: the true robot inside the box (no payload),
            # the disturbance within disturbance_bound, the measurement noise within the band
            outside = payload or (k / rate >= disturbance_start and disturbance_over) or \
                np.any(np.abs(q - q_true[k]) > band_q) or np.any(np.abs(qd - qd_true[k]) > band_qd)
            xi_bound[k] = math.nan if outside else d.xi_bound
            xi_norm[k] = float(np.linalg.norm(ctl.integral))  # the e, de parts are added after the loop
            rho10[k] = float(np.linalg.norm(bound10.rho(q, qd, ctl.y) + ctl.deployment.friction(qd)[1]))
        saturated[k], rate_limited[k] = "saturated" in d.flags, "rate_limited" in d.flags
        # a tuner update is a new PSD value (the diagnostics repeat the last one in between)
        if d.psd_max is not None and d.psd_max != last_psd:
            tuner_t.append(k / rate)
            psd.append(d.psd_max)
            last_psd = d.psd_max
        if progress is not None and (k + 1) % report_every == 0:
            progress((k + 1) / rate)
    wall = time.perf_counter() - start
    has_tuner = robust
    if robust:  # eq. 22's xi = (int e, e, de) with the true e and de (qd_d by differentiating q_d)
        de = np.gradient(q_d, 1.0 / rate, axis=0) - qd_true
        xi_norm = np.sqrt(xi_norm ** 2 + np.sum(np.square(q_d - q_true), axis=1) + np.sum(np.square(de), axis=1))
    band = (psd_noise_level(settings.sigma_u_min, rate), psd_noise_level(settings.sigma_u_max, rate)) \
        if has_tuner else None
    return SimulationResult(
        assembly=assembly.name, controller=controller_kind, joint_names=model.joint_names, rate_hz=rate,
        delay_cycles=delay_cycles, t=np.arange(steps) / rate, q_true=q_true, q_d=q_d, e=q_d - q_true, tau=tau,
        tau_robust=tau_r, kappa_c=kappa_c, kappa_eff=kappa_eff, rho_norm=rho, saturated=saturated,
        rate_limited=rate_limited, tuner_t=np.asarray(tuner_t), psd_max=np.asarray(psd), psd_band=band,
        psd_cutoff_hz=float(settings.psd_cutoff_hz),
        disturbance_start_s=plant_spec.disturbance_start_s if plant_spec.disturbance_nm else math.inf, wall_s=wall,
        xi_norm=xi_norm if robust else None, xi_bound=xi_bound if robust else None,
        rho10_norm=rho10 if robust else None)


def scaled_uncertainty(assembly: Assembly, library: ModuleLibrary, factor: float) -> RobotModel:
    """The assembly's model with every relative bound (and the CoM floor) of the library times
    ``factor`` (paper Fig. 9's "model errors x10"); module overrides are not scaled."""
    u = library.uncertainty
    spec = UncertaintySpec({c: factor * e for c, e in u.relative.items()}, factor * u.com_floor_m)
    return build_model(assembly, make_library(library.name, list(library.modules.values()), spec, library.gravity))


# ---------------------------------------------------------------------------------------------
# Metrics
# ---------------------------------------------------------------------------------------------
def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else math.nan


def highpass(x: np.ndarray, rate_hz: float, cutoff_hz: float) -> np.ndarray:
    """The content of each column of ``x`` (k, n) above ``cutoff_hz`` (FFT, bins below zeroed)."""
    # FFT high-pass of the commanded torque, the band the tuner's PSD (eq. 30) looks at
    spectrum = np.fft.rfft(x, axis=0)
    freqs = np.fft.rfftfreq(x.shape[0], 1.0 / rate_hz)
    spectrum[freqs <= cutoff_hz] = 0.0
    return np.fft.irfft(spectrum, n=x.shape[0], axis=0)


def recovery_time(result: SimulationResult) -> float | None:
    """Seconds after the disturbance step from which on the RMS error norm (over the rest of the
    run) is back within 1.5x its RMS over the 5 s before the step; None if never (or no step)."""
    start = result.disturbance_start_s
    if not start < result.duration_s:
        return None
    norm, t = result.error_norm, result.t
    pre = _rms(norm[(t >= start - PRE_DISTURBANCE_S) & (t < start)])
    after = np.square(norm[t >= start])
    tail_ms = np.cumsum(after[::-1])[::-1] / np.arange(after.size, 0, -1)  # mean square from k to the end
    tail_ms = tail_ms[:max(after.size - int(round(RECOVERY_MIN_TAIL_S * result.rate_hz)), 0)]
    back = np.flatnonzero(tail_ms <= (RECOVERY_FACTOR * pre) ** 2)
    return float(back[0] / result.rate_hz) if back.size else None


def _tuner_response(result: SimulationResult) -> dict:
    """Fig. 12: at the tuner updates whose max PSD_m is above the band, how often kappa_C came down (the value
    after the update below the one before), and how many such updates there were."""
    if result.psd_band is None or not result.tuner_t.size:
        return {"psd_above_band_updates": None, "kappa_down_when_psd_above_fraction": None}
    k = np.minimum(np.round(result.tuner_t * result.rate_hz).astype(int), result.kappa_c.size - 2)
    above = result.psd_max > result.psd_band[1]
    down = result.kappa_c[k + 1] < result.kappa_c[k]
    return {"psd_above_band_updates": int(above.sum()),
            "kappa_down_when_psd_above_fraction": float(down[above].mean()) if above.any() else None}


def metrics(result: SimulationResult) -> dict:
    """Tracking, torque and tuning figures of one run (errors use the true joint positions)."""
    norm, t = result.error_norm, result.t
    start = result.disturbance_start_s
    disturbed = start < result.duration_s
    hf = highpass(result.tau, result.rate_hz, result.psd_cutoff_hz)
    m = {
        "rms_error_rad": _rms(norm),
        "max_error_rad": float(norm.max()),
        "rms_error_per_joint_rad": [_rms(result.e[:, i]) for i in range(result.e.shape[1])],
        "rms_error_before_disturbance_rad": _rms(norm[(t >= start - PRE_DISTURBANCE_S) & (t < start)])
        if disturbed else None,
        "rms_error_after_disturbance_rad": _rms(norm[t >= start]) if disturbed else None,
        "recovery_time_s": recovery_time(result) if disturbed else None,
        "torque_rms_nm": _rms(np.linalg.norm(result.tau, axis=1)),
        "torque_highfreq_rms_nm": _rms(np.linalg.norm(hf, axis=1)),
        "saturated_fraction": float(result.saturated.mean()),
        "rate_limited_fraction": float(result.rate_limited.mean()),
        "delay_cycles": result.delay_cycles,
        "kappa_final": float(result.kappa_c[-1]) if result.psd_band is not None else None,
        "kappa_max": float(result.kappa_c.max()) if result.psd_band is not None else None,
        "kappa_eff_min_margin": float((result.kappa_eff - 1.0 - result.rho_norm).min())
        if result.psd_band is not None else None,
        "kappa_floor_active_fraction": float(np.mean(result.kappa_c < 1.0 + result.rho_norm))
        if result.psd_band is not None else None,
        "tuner_updates": int(result.tuner_t.size),
        "psd_in_band_fraction": None,
        "psd_in_band_after_entry_fraction": None,
        "kappa_floor_x10_fraction": float(np.mean(result.kappa_c < 1.0 + result.rho10_norm))
        if result.rho10_norm is not None else None,
        **_tuner_response(result),
        **xi_metrics(result),
        "realtime_factor": result.duration_s / result.wall_s if result.wall_s > 0 else math.inf,
    }
    if result.psd_band is not None:
        late = result.psd_max[result.tuner_t >= PSD_SETTLING_S]
        lo, hi = result.psd_band
        m["psd_in_band_fraction"] = float(np.mean((late >= lo) & (late <= hi))) if late.size else None
        inside = np.flatnonzero((result.psd_max >= lo) & (result.psd_max <= hi))
        if inside.size:  # of the tuner updates from the first one inside the band on
            after = result.psd_max[inside[0]:]
            m["psd_in_band_after_entry_fraction"] = float(np.mean((after >= lo) & (after <= hi)))
    return m


def xi_metrics(result: SimulationResult) -> dict:
    """The ultimate bound against the run, on the cycles where its premise held (a finite bound): how
    often ||xi|| was above it, over the run and after the first cycle inside it (the transient), how
    loose it was (the least ratio of bound to ||xi||; 1: attained), and the fraction of cycles it was void."""
    if result.xi_norm is None:
        return {"xi_bound_max": None, "xi_norm_max": None, "xi_outside_bound_fraction": None,
                "xi_outside_after_transient_fraction": None, "xi_bound_over_norm_min": None,
                "xi_bound_void_fraction": None}
    held = np.isfinite(result.xi_bound)
    bound, norm = result.xi_bound[held], result.xi_norm[held]
    outside = norm > bound
    inside = np.flatnonzero(~outside)
    moving = norm > 0
    return {"xi_bound_max": float(bound.max()) if bound.size else None, "xi_norm_max": float(result.xi_norm.max()),
            "xi_outside_bound_fraction": float(outside.mean()) if bound.size else None,
            "xi_outside_after_transient_fraction": float(outside[inside[0]:].mean()) if inside.size else
            (1.0 if bound.size else None),
            "xi_bound_over_norm_min": float(np.min(bound[moving] / norm[moving])) if moving.any() else None,
            "xi_bound_void_fraction": float(1.0 - held.mean())}


# ---------------------------------------------------------------------------------------------
# Scenario files
# ---------------------------------------------------------------------------------------------
# figure kinds a scenario may ask for (drawn by cli.figures); those marked need a robust run
FIGURE_KINDS = {"error_norms": False, "joint_errors": False, "error_norm": False, "tuning": True, "torques": False,
                "torques_kappa": True}
_SCENARIO_KEYS = {"name", "description", "assemblies", "controllers", "duration_s", "plant", "control",
                  "trajectory", "figures"}


@dataclass(frozen=True, eq=False)
class Scenario:
    """A set of runs: every assembly with every controller, under one plant spec and settings."""

    name: str
    description: str
    assemblies: tuple[Assembly, ...]
    controllers: tuple[str, ...]
    duration_s: float
    plant: PlantSpec
    control: ControlSettings
    trajectory: dict  # trajectory_of spec, instantiated per assembly
    figures: tuple[str, ...]  # figure kinds for cli.figures

    def trajectory_for(self, assembly: Assembly, library: ModuleLibrary | None = None) -> Trajectory:
        return trajectory_of(self.trajectory, build_model(assembly, library), "scenario.trajectory")


def scenario_from_dict(data: dict) -> Scenario:
    """A scenario from its JSON object; every field is checked (InputError names the field)."""
    w = "scenario"
    check_keys(data, _SCENARIO_KEYS, w)
    for key in ("name", "assemblies", "controllers", "duration_s", "trajectory"):
        if key not in data:
            raise InputError(f"{w}.{key}", "missing")
    if not isinstance(data["name"], str) or not data["name"]:
        raise InputError(f"{w}.name", "must be a non-empty string")
    names = data["assemblies"]
    if not isinstance(names, list) or not names or not all(isinstance(a, str) for a in names):
        raise InputError(f"{w}.assemblies", "must be a non-empty list of assembly names or paths")
    assemblies = []
    for k, a in enumerate(names):
        try:
            assemblies.append(load_assembly(a))
        except InputError as e:
            raise InputError(f"{w}.assemblies[{k}] ({a!r}): {e.where}", e.reason) from None
    controllers = data["controllers"]
    if not isinstance(controllers, list) or not controllers or any(c not in CONTROLLERS for c in controllers):
        raise InputError(f"{w}.controllers", f"must be a non-empty list of {list(CONTROLLERS)}, got {controllers!r}")
    duration = number(data["duration_s"], f"{w}.duration_s")
    if duration <= 0:
        raise InputError(f"{w}.duration_s", f"must be positive, got {duration}")
    plant = PlantSpec.from_dict(data.get("plant", {}), f"{w}.plant")
    if not isinstance(data.get("control", {}), dict):
        raise InputError(f"{w}.control", "must be an object")
    control_d = dict(data.get("control", {}))
    control_d.setdefault("rate_hz", plant.rate_hz)
    control = ControlSettings.from_dict(control_d, f"{w}.control")
    if control.rate_hz != plant.rate_hz:
        raise InputError(f"{w}.control.rate_hz", f"{control.rate_hz} Hz differs from plant.rate_hz {plant.rate_hz} Hz")
    figures = data.get("figures", [])
    if not isinstance(figures, list) or any(f not in FIGURE_KINDS for f in figures):
        raise InputError(f"{w}.figures", f"must be a list of figure kinds from {sorted(FIGURE_KINDS)}, got {figures!r}")
    for f in figures:
        if FIGURE_KINDS[f] and "robust" not in controllers:
            raise InputError(f"{w}.figures", f"{f!r} shows the tuner: needs 'robust' among the controllers")
    scenario = Scenario(data["name"], str(data.get("description", "")), tuple(assemblies), tuple(controllers),
                        duration, plant, control, data["trajectory"], tuple(figures))
    for a in assemblies:  # a bad trajectory or disturbance fails now, not mid-run
        model = scenario.trajectory_for(a)
        if plant.disturbance_nm and len(plant.disturbance_nm) != model.dof:
            raise InputError(f"{w}.plant.disturbance_nm", f"has {len(plant.disturbance_nm)} entries, assembly "
                                                          f"{a.name!r} has {model.dof} joints")
    return scenario


def load_scenario(ref: str | Path) -> Scenario:
    path = resolve_scenario(ref)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        known = ", ".join(list_scenarios())
        raise InputError("scenario", f"not found: {ref!r} (shipped scenarios: {known})") from None
    except json.JSONDecodeError as e:
        raise InputError("scenario", f"{path.name} is not valid JSON: {e}") from None
    return scenario_from_dict(data)


def run_scenario(scenario: Scenario, *, duration_s: float | None = None, seed: int | None = None,
                 delay_cycles: int = 0,
                 progress: Callable[[str, float], None] | None = None) -> list[SimulationResult]:
    """Every (assembly, controller) run of the scenario; ``seed`` replaces the plant's and the
    controller's seeds; ``delay_cycles`` and ``progress(label, simulated_seconds)`` go to ``run``."""
    duration = scenario.duration_s if duration_s is None else duration_s
    plant, control = scenario.plant, scenario.control
    if seed is not None:
        plant, control = replace(plant, seed=seed), replace(control, seed=seed)
    results = []
    for assembly in scenario.assemblies:
        library = load_library(assembly.library, assembly.source_dir)
        trajectory = scenario.trajectory_for(assembly, library)
        for kind in scenario.controllers:
            label = f"{assembly.name}/{kind}"
            results.append(run(assembly, plant, control, trajectory, duration, kind, library=library,
                               delay_cycles=delay_cycles, progress=None if progress is None else (lambda s, label=label: progress(label, s))))
    return results
