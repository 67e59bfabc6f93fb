"""ISO 2631-1:1997 frequency weighting W_k (vertical whole-body vibration, seated/standing).

:func:`wk_magnitude` is the product of the standard's Annex A transfer functions (band limiting,
acceleration-velocity transition, upward step; written out in :func:`wk_analog`), whose values
at the one-third-octave centres are its Table 3 (``tests/test_metrics.py`` checks a few).
:func:`wk_weighted_rms` applies the exact analog magnitude in the frequency domain (FFT of the
mean-removed record, Parseval): no start-up transient and no bilinear warping near the Nyquist
frequency of slow logs (a 200 Hz CAN log has its Nyquist frequency at f2 = 100 Hz).
:func:`wk_filter` is the causal time-domain filter (bilinear transform) for plotting.
"""

from __future__ import annotations

import math

import numpy as np

# scipy (~1-2 s to import) only for the digital filter (plots): `pals report` needs only the
# analog magnitude (numpy Horner, as scipy.signal.freqs evaluates it) and numpy's FFT.

# Annex A parameters of W_k [Hz] and quality factors.
F1_HZ, F2_HZ, Q12 = 0.4, 100.0, 1.0 / math.sqrt(2.0)
F3_HZ, F4_HZ, Q4 = 12.5, 12.5, 0.63
F5_HZ, Q5, F6_HZ, Q6 = 2.37, 0.91, 3.35, 0.91


def _poly_mul(*polys: np.ndarray) -> np.ndarray:
    out = np.array([1.0])
    for p in polys:
        out = np.polymul(out, p)
    return out


def wk_analog(band_limiting_lowpass: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """``(b, a)`` polynomial coefficients in s of the analog W_k (highest power first).

    W_k = H_h H_l H_t H_s (s = j 2 pi f; dimensionless gain on acceleration), ISO 2631-1 Annex A:
    band limiting, 2nd-order Butterworth high-pass at f1 = 0.4 Hz and low-pass at f2 = 100 Hz
    (Q1 = Q2 = 1/sqrt(2)): H_h = s^2 / (s^2 + w1 s/Q1 + w1^2), H_l = w2^2 / (s^2 + w2 s/Q2 +
    w2^2); acceleration-velocity transition, f3 = f4 = 12.5 Hz, Q4 = 0.63:
    H_t = (1 + s/w3) / (1 + s/(Q4 w4) + s^2/w4^2); upward step, f5 = 2.37 Hz, Q5 = 0.91,
    f6 = 3.35 Hz, Q6 = 0.91: H_s = (1 + s/(Q5 w5) + s^2/w5^2) / (1 + s/(Q6 w6) + s^2/w6^2)
    (w5/w6)^2. ``band_limiting_lowpass=False`` leaves H_l out.
    """
    w1, w2, w3, w4, w5, w6 = (2.0 * math.pi * f for f in (F1_HZ, F2_HZ, F3_HZ, F4_HZ, F5_HZ, F6_HZ))
    num = [
        np.array([1.0, 0.0, 0.0]),  # H_h numerator s^2
        np.array([1.0 / w3, 1.0]),  # H_t numerator
        np.array([1.0 / w5**2, 1.0 / (Q5 * w5), 1.0]) * (w5 / w6) ** 2,
    ]  # H_s numerator
    den = [
        np.array([1.0, w1 / Q12, w1**2]),
        np.array([1.0 / w4**2, 1.0 / (Q4 * w4), 1.0]),
        np.array([1.0 / w6**2, 1.0 / (Q6 * w6), 1.0]),
    ]
    if band_limiting_lowpass:
        num.append(np.array([w2**2]))
        den.append(np.array([1.0, w2 / Q12, w2**2]))
    return _poly_mul(*num), _poly_mul(*den)


def wk_magnitude(frequency_hz: np.ndarray | float) -> np.ndarray:
    """|W_k(j*2*pi*f)| (dimensionless) at ``frequency_hz`` [Hz]."""
    b, a = wk_analog()
    f = np.atleast_1d(np.asarray(frequency_hz, dtype=float))
    w2 = (2.0 * math.pi * f) ** 2
    return np.sqrt(_abs2_at_jw(b, w2) / _abs2_at_jw(a, w2))


def _abs2_at_jw(p: np.ndarray, w2: np.ndarray) -> np.ndarray:
    """|P(j*w)|^2 of the real polynomial ``p`` (highest power first) at ``w2`` = w^2 [rad^2/s^2]:
    P(jw) = E(w^2) + j*w*O(w^2) with E, O its even and odd parts (signs of j^k folded in), so
    |P|^2 = E^2 + w^2*O^2 in real arithmetic (4x less work than complex Horner on an FFT's
    million bins; the same value to rounding)."""
    c = np.asarray(p, dtype=float)[::-1]  # lowest power first
    even = c[0::2] * (-1.0) ** np.arange(c[0::2].size)
    odd = c[1::2] * (-1.0) ** np.arange(c[1::2].size)
    e = np.polyval(even[::-1], w2)
    o = np.polyval(odd[::-1], w2) if odd.size else np.zeros_like(w2)
    return e * e + w2 * (o * o)


def wk_sos(fs_hz: float) -> np.ndarray:
    """Digital W_k as second-order sections for sample rate ``fs_hz`` [Hz] (bilinear transform).

    The band-limiting low-pass (f2 = 100 Hz) is left out when it lies above 0.4*fs: a log sampled
    that slowly has no content near f2, and the bilinear map would fold the pole pair onto the
    Nyquist frequency.
    """
    from scipy import signal

    b, a = wk_analog(band_limiting_lowpass=F2_HZ < 0.4 * fs_hz)
    z, p, k = signal.tf2zpk(b, a)
    zd, pd_, kd = signal.bilinear_zpk(z, p, k, fs_hz)
    return signal.zpk2sos(zd, pd_, kd)


def wk_filter(acceleration_m_s2: np.ndarray, fs_hz: float) -> np.ndarray:
    """Causal W_k-weighted acceleration [m/s^2] of a uniformly sampled record."""
    from scipy import signal

    return signal.sosfilt(wk_sos(fs_hz), np.asarray(acceleration_m_s2, dtype=float))


def wk_weighted_rms(acceleration_m_s2: np.ndarray, fs_hz: float) -> float:
    """ISO 2631-1 W_k-weighted r.m.s. acceleration a_w [m/s^2] of a uniformly sampled record.

    a_w = sqrt(sum_k |W_k(f_k)|^2 |X_k|^2 / (N_fft * N)) over the one-sided spectrum of the
    mean-removed record (Parseval), i.e. the r.m.s. of the record filtered by the exact analog W_k.
    The mean is removed first (W_k has zero gain at 0 Hz).
    """
    x = np.asarray(acceleration_m_s2, dtype=float)
    x = x[np.isfinite(x)]
    n = x.size
    if n < 2:
        return float("nan")
    x = x - x.mean()
    # Zero-pad to a length with small prime factors: an FFT of a length with a large prime
    # factor (a resampled CAN record can have one) is 20x slower. Padding keeps Parseval
    # (sum x^2 = sum |X_k|^2 / n_fft) and only interpolates the spectrum, which the smooth
    # |W_k|^2 does not notice.
    n_fft = next_fast_len(n)
    spectrum = np.fft.rfft(x, n_fft)
    f = np.fft.rfftfreq(n_fft, d=1.0 / fs_hz)
    weight = wk_magnitude(f)
    power = np.abs(spectrum * weight) ** 2
    # one-sided: bins other than DC and (even n_fft) Nyquist stand for two of the two-sided bins
    factor = np.full(power.shape, 2.0)
    factor[0] = 1.0
    if n_fft % 2 == 0:
        factor[-1] = 1.0
    return float(math.sqrt(np.sum(factor * power) / (n_fft * n)))


def next_fast_len(n: int) -> int:
    """Smallest length >= ``n`` whose only prime factors are 2, 3 and 5 (the lengths pocketfft,
    numpy's and scipy's FFT, transforms fastest; scipy.fft.next_fast_len(n, real=True))."""
    if n <= 6:
        return max(n, 1)
    best = 1 << (n - 1).bit_length()  # a power of two is always a candidate
    p5 = 1
    while p5 < best:
        p35 = p5
        while p35 < best:
            # smallest power-of-two multiple of p35 that reaches n
            q = -(-n // p35)
            m = p35 * (1 << (q - 1).bit_length())
            best = min(best, m)
            p35 *= 3
        p5 *= 5
    return best
