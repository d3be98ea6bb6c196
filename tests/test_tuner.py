"""PSD-based online regulation of kappa_C (paper Sec. III.C, eqs. 29-31).

The PSD estimator is checked against scipy.signal.periodogram and against the closed form
2 sigma^2 T_s of white noise (eq. 30); the update against eq. 31 written out.
"""
import numpy as np
import pytest
import scipy.signal

from shared.control.tuner import WELCH_BATCHES, KappaTuner, hamming, mean_psd, psd_noise_level
from shared.core.errors import InputError

RATE = 500.0
CUTOFF = 50.0
L = 128


def make_tuner(dof=3, window=L, kappa_init=40.0, kappa_max=1e6, pause_speed=0.02, gain=0.02):
    return KappaTuner(dof, rate_hz=RATE, window=window, gain=gain, sigma_u_min=2.4, sigma_u_max=2.8,
                      cutoff_hz=CUTOFF, pause_speed=pause_speed, kappa_init=kappa_init, kappa_max=kappa_max)


def feed(tuner, batch, rho_norm=0.0, speed=1.0):
    """Push the rows of ``batch``; the results of the pushes."""
    return [tuner.push(row, rho_norm, speed) for row in batch]


def test_window_is_the_symmetric_hamming_window():
    np.testing.assert_allclose(hamming(L), np.hamming(L), rtol=0, atol=1e-15)
    assert hamming(L)[0] == pytest.approx(0.08) and hamming(L)[-1] == pytest.approx(0.08)


def test_mean_psd_matches_scipy_periodogram():
    rng = np.random.default_rng(1)
    x = rng.normal(0.0, 1.7, (L, 4)) + np.linspace(0, 3, L)[:, None]
    f, S = scipy.signal.periodogram(x, fs=RATE, window=np.hamming(L), detrend="constant",
                                    scaling="density", axis=0)
    keep = (f > CUTOFF) & (f < RATE / 2)
    np.testing.assert_allclose(mean_psd(x, RATE, CUTOFF), S[keep].mean(axis=0), rtol=1e-10)


@pytest.mark.parametrize("sigma", [0.3, 2.6])
def test_white_noise_gives_2_sigma2_ts(sigma):
    rng = np.random.default_rng(7)
    batches = rng.normal(0.0, sigma, (300, L, 8))
    t = np.arange(L)[:, None] / RATE
    slow = 20.0 + 5.0 * sigma * np.sin(2 * np.pi * 3.0 * t)  # offset and a slow motion below the cut-off
    estimates = np.array([mean_psd(b + slow, RATE, CUTOFF) for b in batches])
    expected = 2.0 * sigma ** 2 / RATE
    assert psd_noise_level(sigma, RATE) == pytest.approx(expected)
    assert estimates.mean() == pytest.approx(expected, rel=0.05)


def test_tuner_raises_kappa_below_the_band_by_eq31():
    tuner = make_tuner()
    rng = np.random.default_rng(2)
    results = feed(tuner, rng.normal(0.0, 1.0, (L, 3)))
    assert results[:-1] == [None] * (L - 1)
    psd = tuner.last_psd
    assert psd < psd_noise_level(2.4, RATE)
    target = 0.5 * (psd_noise_level(2.4, RATE) + psd_noise_level(2.8, RATE))
    assert results[-1] == pytest.approx(40.0 * (1 + 0.02 * (target - psd) / target), rel=1e-12)
    assert results[-1] > 40.0


def test_tuner_lowers_kappa_above_the_band():
    tuner = make_tuner()
    rng = np.random.default_rng(3)
    kappa = feed(tuner, rng.normal(0.0, 5.0, (L, 3)))[-1]
    assert tuner.last_psd > psd_noise_level(2.8, RATE)
    assert kappa < 40.0


def test_tuner_holds_kappa_inside_the_band():
    tuner = make_tuner()
    inside = 0.5 * (psd_noise_level(2.4, RATE) + psd_noise_level(2.8, RATE))
    assert tuner.update(inside, 0.0) == 40.0
    # a long single-joint batch of white noise in the band: its PSD estimate is within the band
    long = make_tuner(dof=1, window=4096)
    kappa = feed(long, np.random.default_rng(4).normal(0.0, 2.6, (4096, 1)))[-1]
    assert psd_noise_level(2.4, RATE) < long.last_psd < psd_noise_level(2.8, RATE)
    assert kappa == 40.0


def test_kappa_never_below_one_plus_rho_and_never_above_kappa_max():
    rng = np.random.default_rng(5)
    tuner = make_tuner()
    kappa = feed(tuner, rng.normal(0.0, 50.0, (L, 3)), rho_norm=120.0)[-1]  # far above the band
    assert kappa == pytest.approx(121.0)
    capped = make_tuner(kappa_max=45.0)
    for _ in range(20):
        kappa = feed(capped, rng.normal(0.0, 0.1, (L, 3)))[-1]  # far below the band: keeps raising
        assert kappa <= 45.0
    assert kappa == 45.0
    # the stability floor wins over the sampling-rate cap
    assert capped.update(psd_noise_level(0.1, RATE), 60.0) == 61.0


def test_tuner_pauses_and_discards_the_batch_while_the_reference_is_slow():
    tuner = make_tuner()
    rng = np.random.default_rng(6)
    noise = rng.normal(0.0, 1.0, (3 * L, 3))
    assert feed(tuner, noise[:L], speed=0.01) == [None] * L
    assert tuner.paused and tuner.kappa == 40.0 and tuner.last_psd is None
    feed(tuner, noise[:L - 1])
    assert not tuner.paused
    assert tuner.push(noise[0], 0.0, 0.0) is None  # a slow sample discards the partial batch
    assert feed(tuner, noise[L:2 * L - 1]) == [None] * (L - 1)
    assert tuner.kappa == 40.0
    assert tuner.push(noise[2 * L - 1], 0.0, 1.0) is not None
    assert tuner.kappa > 40.0
    np.testing.assert_allclose(tuner.last_psd, mean_psd(noise[L:2 * L], RATE, CUTOFF).max(), rtol=1e-12)


def test_reset_restarts_from_the_initial_kappa():
    tuner = make_tuner()
    feed(tuner, np.random.default_rng(8).normal(0.0, 0.5, (L, 3)))
    assert tuner.kappa != 40.0
    tuner.reset()
    assert tuner.kappa == 40.0 and tuner.last_psd is None


def test_cutoff_above_nyquist_is_refused():
    with pytest.raises(InputError) as err:
        KappaTuner(2, rate_hz=RATE, window=L, gain=0.02, sigma_u_min=2.4, sigma_u_max=2.8,
                   cutoff_hz=RATE / 2, pause_speed=0.0, kappa_init=40.0, kappa_max=100.0)
    assert err.value.where == "control.psd_cutoff_hz"


def test_welch_estimate_is_unbiased_and_calmer_on_white_noise():
    """tuner_psd "welch": the same 2 sigma^2 T_s (eq. 30) on white noise, the updates' scatter well
    below the one-batch periodogram's (theory: about 1/sqrt(29) with 31 half-overlapping Hamming
    segments); a pause empties its history, so the next update uses one batch again."""
    rng = np.random.default_rng(8)
    noise = rng.normal(0.0, 2.6, (200 * L, 3))
    estimates = {}
    for psd in ("paper", "welch"):
        tuner = KappaTuner(3, rate_hz=RATE, window=L, gain=0.0, sigma_u_min=2.4, sigma_u_max=2.8, cutoff_hz=CUTOFF,
                           pause_speed=0.02, kappa_init=40.0, kappa_max=1e6, psd=psd)
        feed(tuner, noise[:WELCH_BATCHES * L])  # the Welch history filled
        values = []
        for k in range(WELCH_BATCHES, 200):
            feed(tuner, noise[k * L:(k + 1) * L])
            values.append(tuner.last_psd)
        estimates[psd] = np.array(values)
    # max over 3 joints of PSD_m: the level is near 2 sigma^2 T_s (the max biases it up a little)
    for v in estimates.values():
        assert np.median(v) == pytest.approx(psd_noise_level(2.6, RATE), rel=0.15)
    assert np.std(estimates["welch"]) < 0.35 * np.std(estimates["paper"])
    tuner = KappaTuner(3, rate_hz=RATE, window=L, gain=0.0, sigma_u_min=2.4, sigma_u_max=2.8, cutoff_hz=CUTOFF,
                       pause_speed=0.02, kappa_init=40.0, kappa_max=1e6, psd="welch")
    feed(tuner, noise[:3 * L])
    feed(tuner, noise[:1], speed=0.0)  # paused: the history is dropped
    feed(tuner, noise[5 * L:6 * L])
    assert tuner.last_psd == pytest.approx(float(mean_psd(noise[5 * L:6 * L], RATE, CUTOFF).max()), rel=1e-12)


def test_unknown_psd_estimator_is_refused():
    with pytest.raises(InputError) as err:
        KappaTuner(3, rate_hz=RATE, window=L, gain=0.02, sigma_u_min=2.4, sigma_u_max=2.8, cutoff_hz=CUTOFF,
                   pause_speed=0.02, kappa_init=40.0, kappa_max=1e6, psd="bartlett")
    assert err.value.where == "control.tuner_psd"
