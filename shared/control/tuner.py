"""Online regulation of the robust gain kappa_C from the PSD of the robust torque (paper Sec. III.C).

Batches of L samples of u_r = kappa z per joint are Hamming-windowed (eq. 29), their one-sided PSD
is averaged over the bins above a cut-off, and kappa_C is moved towards the PSD band that
corresponds to torque-noise standard deviations [sigma_u,min, sigma_u,max] (eqs. 30-31).

Two estimators of PSD_m (``ControlSettings.tuner_psd``): "paper", the periodogram of the one batch
that just completed (eq. 29, the paper's); "welch", a calmer estimate at the same update rate: the
last WELCH_BATCHES = 16 batches (fewer right after a start or a pause) cut into segments of one batch
length with 50 % overlap (31 segments), each mean-removed and Hamming-windowed, their PSDs averaged
(Welch 1967). Its scatter is about 1/sqrt(16 · 1.8) of the periodogram's, for a delay of up to 16
batches (4 s at 500 Hz). Why 16: with a constant P the robust torque's high-frequency level still
drifts with the trajectory (about 7 % over a few seconds on paper-5), and the hysteresis of eq. 31
parks kappa_C at the band edge it entered from; 4 batches (0.77 of the updates in the band after
the first entry on paper-5) and 8 (0.79) left too much of the scatter, 16 reach 0.83. On the
Panda it does not help as much: there the level of the applied torque (its torque-rate limit
binds in about a third of the cycles) swings by about +-9 % with the trajectory's period of 15-20
s, more than the band's +-7 % and too slow for any average of a few seconds, while its small
tuner_lambda (0.0025) brings it back only slowly (0.46 of the updates in the band after the first
entry, which comes after about 200 s).
"""
from __future__ import annotations

import math

import numpy as np

from shared.core.errors import InputError

TUNER_PSD = ("paper", "welch")
WELCH_BATCHES = 16  # batches the Welch estimate spans


def hamming(length: int) -> np.ndarray:
    """w(n) = 0.54 - 0.46 cos(2 pi n / N), n = 0..N, N = L - 1."""
    # eq. 29
    n = np.arange(length)
    return 0.54 - 0.46 * np.cos(2.0 * math.pi * n / (length - 1))


def band_bins(length: int, rate_hz: float, cutoff_hz: float) -> np.ndarray:
    """Indices of the rfft bins strictly above ``cutoff_hz`` and below Nyquist."""
    # III.C after eq. 29: the PSD is truncated, only the frequencies above a threshold are kept
    freqs = np.arange(length // 2 + 1) * (rate_hz / length)
    keep = (freqs > cutoff_hz) & (np.arange(freqs.size) < length / 2)
    return np.flatnonzero(keep)


def check_band(window: int, rate_hz: float, cutoff_hz: float) -> None:
    """InputError unless at least one PSD bin lies above the cut-off and below Nyquist."""
    if band_bins(window, rate_hz, cutoff_hz).size == 0:
        raise InputError("control.psd_cutoff_hz", f"{cutoff_hz} Hz leaves no PSD bin below Nyquist "
                                                  f"({rate_hz / 2} Hz) with a {window}-sample window")


def psd_noise_level(sigma: float, rate_hz: float) -> float:
    """PSD of white noise of standard deviation ``sigma`` sampled at ``rate_hz``."""
    # eq. 30: PSD_m = 2 sigma^2 T_s
    return 2.0 * sigma * sigma / rate_hz


class PsdEstimator:
    """PSD_m per column of an (L, n) batch: the one-sided PSD averaged over the bins above the
    cut-off (window, bins and normalisation precomputed for batches of ``length`` samples). The
    batch mean is removed first so that a large constant robust torque cannot leak into the high
    bins through the window's side lobes."""

    def __init__(self, length: int, rate_hz: float, cutoff_hz: float):
        check_band(length, rate_hz, cutoff_hz)
        self._window = hamming(length)[:, None]
        self._bins = band_bins(length, rate_hz, cutoff_hz)
        self._scale = 2.0 / (rate_hz * float(np.sum(self._window ** 2)))

    def __call__(self, batch: np.ndarray) -> np.ndarray:
        # eqs. 29-30: S = 2 |FFT(w x)|^2 / (f_s sum w^2), white noise of std sigma gives 2 sigma^2 T_s
        spectrum = np.fft.rfft((batch - batch.mean(axis=0)) * self._window, axis=0)[self._bins]
        return (self._scale * (spectrum.real ** 2 + spectrum.imag ** 2)).mean(axis=0)


def mean_psd(batch: np.ndarray, rate_hz: float, cutoff_hz: float) -> np.ndarray:
    """PSD_m per column of ``batch`` (L, n) (see ``PsdEstimator``)."""
    batch = np.asarray(batch, dtype=float)
    return PsdEstimator(batch.shape[0], rate_hz, cutoff_hz)(batch)


class KappaTuner:
    """kappa_C regulation by eq. 31 over batches of the robust torque, with a preallocated buffer.

    ``push`` is called every control cycle; it returns the new kappa_C when a batch completes and
    None otherwise. A batch is discarded while the reference is slow (||qd_d|| < pause_speed)."""

    def __init__(self, dof: int, *, rate_hz: float, window: int, gain: float, sigma_u_min: float,
                 sigma_u_max: float, cutoff_hz: float, pause_speed: float, kappa_init: float,
                 kappa_max: float, psd: str = "paper"):
        if window < 8:
            raise InputError("control.tuner_window", f"must be at least 8 samples, got {window}")
        if psd not in TUNER_PSD:
            raise InputError("control.tuner_psd", f"must be one of {list(TUNER_PSD)}, got {psd!r}")
        self._psd = PsdEstimator(window, rate_hz, cutoff_hz)
        self._history = np.zeros((WELCH_BATCHES * window, dof)) if psd == "welch" else None
        self.gain = gain
        self.psd_min = psd_noise_level(sigma_u_min, rate_hz)
        self.psd_max = psd_noise_level(sigma_u_max, rate_hz)
        self.psd_target = 0.5 * (self.psd_min + self.psd_max)
        self.pause_speed = pause_speed
        self.kappa_init = kappa_init
        self.kappa_max = kappa_max
        self._buffer = np.zeros((window, dof))
        self.reset()

    def reset(self) -> None:
        """Empty the batch and restart from the initial kappa_C."""
        self.kappa = float(self.kappa_init)
        self.last_psd: float | None = None  # max over joints of PSD_m of the last batch
        self.paused = False
        self._count = 0
        self._rho_max = 0.0
        self._batches = 0  # batches in the Welch history

    def update(self, psd_m_max: float, rho_norm_max: float) -> float:
        """One step of eq. 31 with the clamp to [1 + ||rho||, kappa_max] (the lower bound wins)."""
        # eq. 31 with hysteresis band (PSD_min, PSD_max), target PSD_t; eq. 27 lower bound
        kappa = self.kappa
        if not self.psd_min < psd_m_max < self.psd_max:
            kappa *= 1.0 + self.gain * (self.psd_target - psd_m_max) / self.psd_target
        self.kappa = max(min(kappa, self.kappa_max), 1.0 + rho_norm_max)
        return self.kappa

    def push(self, u_r: np.ndarray, rho_norm: float, reference_speed: float) -> float | None:
        """Add one sample of the robust torque; evaluate and update when the batch is full."""
        # III.C: tuning halted (batch discarded) while the robot is moving very slowly
        if reference_speed < self.pause_speed:
            self.paused = True
            self._count = 0
            self._rho_max = 0.0
            self._batches = 0
            return None
        self.paused = False
        self._buffer[self._count] = u_r
        if rho_norm > self._rho_max:
            self._rho_max = rho_norm
        self._count += 1
        if self._count < self._buffer.shape[0]:
            return None
        self._count = 0
        self.last_psd = float(self._estimate().max())
        kappa = self.update(self.last_psd, self._rho_max)
        self._rho_max = 0.0
        return kappa

    def _estimate(self) -> np.ndarray:
        """PSD_m per joint of the batch just completed ("paper") or of the Welch history."""
        if self._history is None:
            return self._psd(self._buffer)
        # Welch: the batch appended to the history, overlapping segments of one batch length averaged
        h, length = self._history, self._buffer.shape[0]
        h[:-length] = h[length:]
        h[-length:] = self._buffer
        self._batches = min(self._batches + 1, WELCH_BATCHES)
        start, hop = h.shape[0] - self._batches * length, length // 2
        segments = [h[k:k + length] for k in range(start, h.shape[0] - length + 1, hop)]
        return self._psd(np.concatenate(segments, axis=1)).reshape(len(segments), -1).mean(axis=0)
