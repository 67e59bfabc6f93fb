"""Backlash compensation factor epsilon(A/alpha) from the describing function (eqs. 26-30).

numpy only (no pydrake). With no torque offset and c_LSS neglected (eq. 28) the LSS-rocker joint
with a gap of 2 alpha is a dead zone, and eq. (29) is the standard dead-zone describing function
epsilon(r) = 1 - (2/pi) [asin(1/r) + (1/r) sqrt(1 - 1/r^2)], r = A/alpha >= 1 (0 for r <= 1):
:func:`epsilon_closed_form`. :func:`epsilon_numeric` is the same first harmonic by
quadrature (a check of the closed form); :func:`epsilon_simulated` integrates the damped
backlash model of eq. (10) and returns the complex ratio of eq. (29). What it gives against
the paper's 0.5-0.7 and the rig's hand-tuned 0.5 (``Parameters.epsilon``): docs/control.md,
"Backlash compensation".
"""

from __future__ import annotations

import math

import numpy as np

from analysis.parameters import Parameters

#: A/alpha grid of :func:`epsilon_table`
TABLE_RATIOS = (1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 3.8, 4.0, 4.2, 5.0, 6.0, 8.0, 10.0, 20.0)


def epsilon_closed_form(a_over_alpha):
    """Dead-zone describing function / k_LSS at amplitude ratio A/alpha (array or scalar)."""
    r = np.asarray(a_over_alpha, dtype=float)
    inv = np.where(r > 1.0, 1.0 / np.maximum(r, 1.0), 1.0)
    eps = 1.0 - (2.0 / math.pi) * (
        np.arcsin(inv) + inv * np.sqrt(np.clip(1.0 - inv * inv, 0.0, None))
    )
    eps = np.where(r > 1.0, eps, 0.0)
    return float(eps) if np.ndim(a_over_alpha) == 0 else eps


def dead_zone(theta_rad, alpha_rad: float):
    """T_s / k_LSS [rad] of the stiff joint with half gap alpha (eq. 10 with c_LSS -> 0)."""
    th = np.asarray(theta_rad, dtype=float)
    return np.sign(th) * np.maximum(np.abs(th) - alpha_rad, 0.0)


def epsilon_numeric(a_over_alpha: float, n: int = 4096) -> float:
    """First Fourier (sine) coefficient of dz(A sin wt) / A by the rectangle rule over one period
    (spectrally accurate for a periodic integrand)."""
    alpha = 1.0
    amp = float(a_over_alpha) * alpha
    phase = 2.0 * math.pi * np.arange(n) / n
    out = dead_zone(amp * np.sin(phase), alpha)
    b1 = 2.0 / n * float(np.sum(out * np.sin(phase)))
    return b1 / amp


def epsilon_simulated(
    a_over_alpha: float,
    frequency_hz: float = 2.0,
    p: Parameters | None = None,
    periods: int = 6,
    steps_per_period: int = 4000,
) -> complex:
    """eq. (29) from a simulation of eq. (10): theta_d = A sin(wt), theta_b the limited integrator
    theta_b' = theta_d' + (k/c)(theta_d - theta_b) clamped to [-alpha, alpha];
    T_s = k (theta_d - theta_b) + c (theta_d' - theta_b'). Returns first harmonic of T_s over
    (A (k + j w c)), from the last period (the initial theta_b = 0 transient has died out)."""
    p = p or Parameters()
    k, c, alpha = p.lss_stiffness_Nm_per_rad, p.lss_damping_Nms_per_rad, p.backlash_half_gap_rad
    amp, w = a_over_alpha * alpha, 2.0 * math.pi * frequency_hz
    dt = 1.0 / (frequency_hz * steps_per_period)
    n = periods * steps_per_period
    t = np.arange(n) * dt
    th_d, dth_d = amp * np.sin(w * t), amp * w * np.cos(w * t)
    th_b = 0.0
    torque = np.empty(n)
    decay = math.exp(-k / c * dt)
    for i in range(n):
        # exact gap update: e = theta_d - theta_b obeys e' = -(k/c) e while in the gap
        if i:
            e = (th_d[i - 1] - th_b) * decay
            th_b = min(max(th_d[i] - e, -alpha), alpha)
            dth_b = 0.0 if abs(th_b) >= alpha else dth_d[i] + k / c * (th_d[i] - th_b)
        else:
            dth_b = dth_d[0]
        torque[i] = k * (th_d[i] - th_b) + c * (dth_d[i] - dth_b)
    last = slice(n - steps_per_period, n)
    ph = w * t[last]
    a1 = 2.0 / steps_per_period * np.sum(torque[last] * np.sin(ph))
    b1 = 2.0 / steps_per_period * np.sum(torque[last] * np.cos(ph))
    first = complex(a1, b1)  # T ~ Re(first * e^{-j...}): sin and cos components
    return first / (amp * complex(k, w * c))


def epsilon_table(ratios=TABLE_RATIOS) -> list[dict[str, float]]:
    """Rows {a_over_alpha, epsilon_closed_form, epsilon_numeric}."""
    return [
        {
            "a_over_alpha": float(r),
            "epsilon_closed_form": epsilon_closed_form(float(r)),
            "epsilon_numeric": epsilon_numeric(float(r)),
        }
        for r in ratios
    ]


def a_over_alpha_from_current(p: Parameters | None = None) -> tuple[float, float]:
    """eq. (30) at the continuous and peak current limits: (max T_LSS / k_LSS + alpha) / alpha,
    T_LSS = K_e i_q G_gbx eta_gbx. The paper writes T_LSS = K_e i_q G_gbx but its [82, 107] N*m
    is that times eta_gbx = 0.7 (0.51*5.62*40*0.7 = 80 N*m, 0.51*7.5*40*0.7 = 107 N*m), which
    gives its [3.5, 4.2]; we include eta_gbx to match."""
    p = p or Parameters()

    def ratio(i_a):
        if (
            p.backlash_half_gap_rad == 0.0
        ):  # no gap: any amplitude is infinitely many gaps (epsilon 1)
            return math.inf
        t_lss = p.torque_constant_Nm_per_A * i_a * p.gearbox_ratio * p.gearbox_efficiency
        return (
            t_lss / p.lss_stiffness_Nm_per_rad + p.backlash_half_gap_rad
        ) / p.backlash_half_gap_rad

    return ratio(p.current_limit_continuous_A), ratio(p.current_limit_peak_A)


def epsilon(p: Parameters | None = None) -> float:
    """The compensation the position scheme applies: ``Parameters.epsilon`` (default 0.5, tuned)."""
    eps = (p or Parameters()).epsilon
    if not 0.0 < eps <= 1.0:
        raise ValueError(f"epsilon must be in (0, 1], got {eps!r}")
    return eps
