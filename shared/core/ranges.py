"""The range of every numeric setting, written once: one table per dataclass (``ControlSettings``,
``PlantSpec``, ``TrajectoryRequest``), read by its ``__post_init__`` (or the message decoder) and by
the HTTP schema, so that the API, ``mrrctl deploy`` and every bus receiver refuse the same values
with the same message: the field, the value and the range."""
from __future__ import annotations

import math
from dataclasses import dataclass

from shared.core.errors import InputError


@dataclass(frozen=True)
class Range:
    """``low``..``high`` (``open_low``: low itself excluded); ``integer``: a whole number; ``off``: a
    special value also accepted (e.g. inf: the tuner off)."""

    low: float
    high: float
    unit: str = ""
    open_low: bool = False
    integer: bool = False
    off: float | None = None

    def text(self) -> str:
        if self.integer:
            return f"{int(self.low)}..{int(self.high)}"
        span = f"{'(' if self.open_low else '['}{self.low:g}, {self.high:g}]"
        return f"{span} {self.unit}".rstrip() + ("" if self.off is None else f" (or {self.off:g}: off)")

    def check(self, value, where: str):
        """``value`` as the core uses it (int or float); InputError naming ``where``, the value, the range."""
        if self.integer:
            ok = type(value) is int and self.low <= value <= self.high
            if not ok:
                raise InputError(where, f"must be an integer in {self.text()}, got {value!r}")
            return value
        number = isinstance(value, (int, float)) and not isinstance(value, bool)
        if number and self.off is not None and value == self.off:
            return float(value)
        above = number and (value > self.low if self.open_low else value >= self.low)
        if not (number and math.isfinite(value) and above and value <= self.high):
            kind = "positive" if self.low > 0 or self.open_low and self.low == 0 else \
                "non-negative" if self.low == 0 else "a finite number"
            raise InputError(where, f"must be {kind} in {self.text()}, got {value!r}")
        return float(value)

    def schema(self) -> dict:
        """The bounds as pydantic ``Field`` arguments."""
        return {"gt" if self.open_low else "ge": self.low, "le": self.high}


TORQUE_NM = 1e4  # the largest torque a setting may name (N m): beyond any module of a modular arm
RATE_HZ = Range(1, 10_000, "Hz")
WATCHDOG_PERIODS = Range(2, 10 ** 6, integer=True)  # periods: 2 at least, so that one late state never trips it
SEED = Range(0, 2 ** 63 - 1, integer=True)

# ControlSettings (shared/control/controller.py); q_weight and disturbance_bound: per entry. Optional fields
# (None: a default derived elsewhere) are checked when given.
CONTROL_RANGES = {
    "rate_hz": RATE_HZ,
    "sigma_u_min": Range(0, 1000, "N m", open_low=True),
    "sigma_u_max": Range(0, 1000, "N m", open_low=True),
    "sigma_qd": Range(0, 10, "rad/s", open_low=True),
    "eta": Range(1, 10),
    "mc_samples": Range(1, 10 ** 6, integer=True),
    "seed": SEED,
    "kappa_init": Range(0, 1e6, open_low=True),
    "tuner_window": Range(8, 2 ** 16, integer=True),
    "tuner_lambda": Range(0, 1, open_low=True),
    "psd_cutoff_hz": Range(0, 5000, "Hz", open_low=True),
    "tuner_pause_speed": Range(0, 100, "rad/s", off=math.inf),
    "disturbance_bound": Range(0, TORQUE_NM, "N m"),
    "integral_limit": Range(0, 1e3, "rad s", open_low=True),
    "q_weight": Range(0, 1e6, open_low=True),
    "q_scale": Range(0, 1e12, open_low=True),
    "friction_smoothing": Range(0, 10, "rad/s", open_low=True),
    "classical_boundary_layer": Range(0, 1e3, open_low=True),
    "watchdog_periods": WATCHDOG_PERIODS,
    "velocity_noise_sigmas": Range(0, 10),
    "sigma_q": Range(0, 0.1, "rad"),
}

# PlantSpec (shared/model/plant_spec.py); model_error: per parameter class (relative), disturbance_nm:
# per joint. Sensor noise may be 0 (a noiseless simulated sensor).
PLANT_RANGES = {
    "rate_hz": RATE_HZ,
    "substeps": Range(1, 1000, integer=True),
    "seed": SEED,
    "sigma_q": Range(0, 0.1, "rad"),
    "sigma_qd": Range(0, 10, "rad/s"),
    "payload_kg": Range(0, 1000, "kg"),
    "disturbance_start_s": Range(0, 1e6, "s", off=math.inf),
    "disturbance_nm": Range(-TORQUE_NM, TORQUE_NM, "N m"),
    "model_error": Range(-0.5, 0.5),
    "watchdog_periods": WATCHDOG_PERIODS,
}

# TrajectoryRequest (shared/wire/messages.py) and the API's TrajectoryIn; target: per joint (the active
# model's joint limits are checked on top by config_api and the controller)
TRAJECTORY_RANGES = {
    "target": Range(-100, 100, "rad"),
    "duration_s": Range(0, 3600, "s", open_low=True),
}
