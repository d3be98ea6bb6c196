"""How a simulated robot differs from the controller's model and how it is sampled (``PlantSpec``):
part of a deployment and of a scenario, read without MuJoCo."""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

from shared.core.errors import InputError
from shared.core.ranges import PLANT_RANGES
from shared.core.validation import check_keys
from shared.model.library import PARAMETER_CLASSES, ModelErrorSpec


@dataclass(frozen=True)
class PlantSpec:
    """How the simulated robot differs from the controller's model, and how it is sampled."""

    rate_hz: float = 500.0  # control rate; torque held between control steps (zero-order hold)
    substeps: int = 4  # physics steps per control period
    model_error: ModelErrorSpec = field(default_factory=ModelErrorSpec)  # default: the nominal robot
    seed: int = 0  # seeds the model error (uniform mode) and the sensor noise
    sigma_q: float = 4e-4  # rad, Gaussian noise on measured q
    sigma_qd: float = 0.03  # rad/s, Gaussian noise on measured qd
    payload_kg: float = 0.0  # unknown payload at the tool (not in the controller's model)
    disturbance_start_s: float = math.inf  # external disturbance: a step of these joint torques
    disturbance_nm: tuple = ()  # from disturbance_start_s on; () = none
    # the bus plant's command watchdog: safe stop after this many control periods without a command
    watchdog_periods: int = 20

    def __post_init__(self):
        w = "plant"
        for name in ("rate_hz", "substeps", "seed", "sigma_q", "sigma_qd", "payload_kg", "disturbance_start_s",
                     "watchdog_periods"):
            PLANT_RANGES[name].check(getattr(self, name), f"{w}.{name}")
        if not isinstance(self.model_error, ModelErrorSpec):
            raise InputError(f"{w}.model_error", "must be a ModelErrorSpec")
        for name in PARAMETER_CLASSES:
            PLANT_RANGES["model_error"].check(getattr(self.model_error, name), f"{w}.model_error.{name}")
        if not isinstance(self.disturbance_nm, tuple):
            raise InputError(f"{w}.disturbance_nm", "must be a tuple of joint torques")
        for k, d in enumerate(self.disturbance_nm):
            PLANT_RANGES["disturbance_nm"].check(d, f"{w}.disturbance_nm[{k}]")

    @classmethod
    def from_dict(cls, d: dict, where: str = "plant") -> "PlantSpec":
        """From JSON: ``model_error`` an object, ``disturbance_start_s`` null or absent for none."""
        check_keys(d, {f.name for f in fields(cls)}, where)
        kw = dict(d)
        if "model_error" in kw:
            kw["model_error"] = ModelErrorSpec.from_dict(kw["model_error"], f"{where}.model_error")
        if kw.get("disturbance_start_s", 0.0) is None:
            kw["disturbance_start_s"] = math.inf
        if "disturbance_nm" in kw:
            if not isinstance(kw["disturbance_nm"], (list, tuple)):
                raise InputError(f"{where}.disturbance_nm", "must be a list of joint torques (N m)")
            kw["disturbance_nm"] = tuple(kw["disturbance_nm"])
        try:
            return cls(**kw)
        except InputError as e:
            raise InputError(e.where.replace("plant", where, 1), e.reason) from None

    def to_dict(self) -> dict:
        me = self.model_error
        return {"rate_hz": self.rate_hz, "substeps": self.substeps, "seed": self.seed,
                "model_error": {"mass": me.mass, "inertia": me.inertia, "com": me.com, "friction": me.friction,
                                "motor_inertia": me.motor_inertia, "mode": me.mode},
                "sigma_q": self.sigma_q, "sigma_qd": self.sigma_qd, "payload_kg": self.payload_kg,
                "disturbance_start_s": None if math.isinf(self.disturbance_start_s) else self.disturbance_start_s,
                "disturbance_nm": list(self.disturbance_nm), "watchdog_periods": self.watchdog_periods}
