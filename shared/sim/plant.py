"""The simulated robot: MuJoCo with the TRUE parameters (nominal perturbed by a model-error spec),
noisy joint sensors, an unknown payload and an external disturbance (paper Sec. IV).

The controller only ever sees ``measure()``; the torque it sends is clipped to the torque limits
and held constant (zero-order hold) over the ``substeps`` physics steps of one control period.
"""
from __future__ import annotations

import mujoco
import numpy as np

from shared.core.errors import InputError
from shared.model.assembly import Assembly
from shared.model.library import GazSigmoid, ModuleLibrary, perturbed_library
from shared.model.library_loader import load_library
from shared.model.plant_spec import PlantSpec
from shared.model.robot import RobotModel, build_model, rest_configuration
from shared.sim.mjcf import mjcf_string


class Plant:
    """One simulated robot. ``step`` advances one control period; ``time`` is in seconds."""

    def __init__(self, assembly: Assembly, spec: PlantSpec, library: ModuleLibrary | None = None,
                 like: Plant | None = None):
        """``like``: a plant of the same assembly, spec and library, whose true model and compiled
        MuJoCo model this one shares (read only) instead of building them again."""
        self.spec = spec
        if like is None:
            if library is None:
                library = load_library(assembly.library, assembly.source_dir)
            self.true_model: RobotModel = build_model(assembly, perturbed_library(library, spec.model_error, spec.seed))
            self.mjcf = mjcf_string(self.true_model, timestep=1.0 / (spec.rate_hz * spec.substeps),
                                    payload_kg=spec.payload_kg, sigmoid="omit",
                                    note=f"true parameters (model error {spec.model_error}, seed {spec.seed}), "
                                         f"payload {spec.payload_kg} kg")
            self._mj = mujoco.MjModel.from_xml_string(self.mjcf)
        else:
            self.true_model, self.mjcf, self._mj = like.true_model, like.mjcf, like._mj
        self.dof = self.true_model.dof
        self.joint_names = self.true_model.joint_names
        if spec.disturbance_nm and len(spec.disturbance_nm) != self.dof:
            raise InputError("plant.disturbance_nm", f"has {len(spec.disturbance_nm)} entries, the assembly "
                                                     f"{assembly.name!r} has {self.dof} joints")
        self._disturbance = np.zeros(self.dof) if not spec.disturbance_nm else np.asarray(spec.disturbance_nm, float)
        self._data = mujoco.MjData(self._mj)
        # the friction MJCF cannot express (sigmoid), applied as a joint torque: (joints, evaluator, its output)
        self._applied_friction = tuple(
            (_index(g.joints), GazSigmoid.evaluator(g.params.nominal), np.zeros(g.joints.size))
            for g in self.true_model.friction if g.kind == GazSigmoid.kind)
        self._no_torque = np.zeros(self.dof)
        self._torque_limit = self.true_model.limits.torque
        self.applied_torque = np.zeros(self.dof)  # the clipped torque of the last step
        self.reset()

    @property
    def time(self) -> float:
        return float(self._data.time)

    def reset(self, q0: np.ndarray | None = None) -> None:
        """Back to rest at ``q0`` (default: the rest configuration) at time 0, with the noise stream restarted from the seed."""
        q0 = rest_configuration(self.true_model.limits) if q0 is None else self._vector(q0, "plant.reset q0")
        lim = self.true_model.limits
        outside = np.flatnonzero((q0 < lim.position_lower) | (q0 > lim.position_upper))
        if outside.size:
            i = int(outside[0])
            raise InputError(f"plant.reset q0[{i}] (joint {self.joint_names[i]!r})",
                             f"{q0[i]} outside the joint range [{lim.position_lower[i]}, {lim.position_upper[i]}]")
        mujoco.mj_resetData(self._mj, self._data)
        self._data.qpos[:] = q0
        mujoco.mj_forward(self._mj, self._data)
        self._rng = np.random.default_rng([self.spec.seed, 1])  # a stream apart from the model error's
        self.applied_torque = np.zeros(self.dof)

    def measure(self) -> tuple[np.ndarray, np.ndarray]:
        """Noisy joint positions and velocities: true values plus white Gaussian noise."""
        # Sec. IV: sensor noise of standard deviation sigma_q, sigma_qd (eq. 24 designs K_D for it)
        q, qd = self.true_state()
        return (q + self.spec.sigma_q * self._rng.standard_normal(self.dof),
                qd + self.spec.sigma_qd * self._rng.standard_normal(self.dof))

    def true_state(self) -> tuple[np.ndarray, np.ndarray]:
        return self._data.qpos.copy(), self._data.qvel.copy()

    def disturbance(self, t: float) -> np.ndarray:
        """External joint torque d of eq. 4 at time ``t``: the configured step."""
        return self._disturbance if t >= self.spec.disturbance_start_s else self._no_torque

    def step(self, tau: np.ndarray) -> None:
        """One control period: clip ``tau`` to the torque limits and hold it over the substeps,
        with the disturbance d and the exact sigmoid friction as applied joint torques (eq. 4:
        M qdd + c + f + g = u + d)."""
        tau = np.clip(self._vector(tau, "plant.step tau"), -self._torque_limit, self._torque_limit)
        self.applied_torque = tau
        data = self._data
        data.ctrl[:] = tau
        applied, qvel = data.qfrc_applied, data.qvel
        for _ in range(self.spec.substeps):
            applied[:] = self.disturbance(data.time)
            for joints, friction, out in self._applied_friction:  # evaluated at the state of this substep
                friction(qvel[joints], out)
                applied[joints] = applied[joints] - out
            mujoco.mj_step(self._mj, data)

    def _vector(self, x, where: str) -> np.ndarray:
        try:
            v = np.asarray(x, dtype=float)
        except (TypeError, ValueError):
            raise InputError(where, "must be a vector of numbers") from None
        if v.shape != (self.dof,):
            raise InputError(where, f"must have shape ({self.dof},), got {v.shape}")
        if not np.all(np.isfinite(v)):
            raise InputError(where, "must be finite (no NaN or inf)")
        return v


def _index(joints: np.ndarray):
    """Joint indices as a slice where they are contiguous (a view, not a copy), else as they are."""
    if joints.size and np.array_equal(joints, np.arange(joints[0], joints[0] + joints.size)):
        return slice(int(joints[0]), int(joints[0]) + joints.size)
    return joints
