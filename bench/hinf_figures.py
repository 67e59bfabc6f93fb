"""The H-inf figures of docs/control.md ("Measured"): gains, norms, Tustin error, 2 Hz ratio.

Default parameters: the position scheme (gains per N*m of rocker torque, through k_LSS
beta1/beta2) and the torque scheme with the default weights, the torque scheme with
``Weights.paper()``; each synthesized by our gamma iteration and by SLICOT SB10AD (no cache).
No assertions.

    python bench/hinf_figures.py
"""

from __future__ import annotations

import control
import numpy as np

from analysis.parameters import Parameters
from drake_systems import hinf, linear_model

BAND_HZ = np.array([0.1, 0.5, 2.0, 5.0, 20.0])


def gains(K, freqs_hz) -> tuple[np.ndarray, np.ndarray]:
    """|K| from the deflection [N*m/m] and from the acceleration [N*m/(m/s^2)]."""
    H = np.asarray(K(1j * 2 * np.pi * np.asarray(freqs_hz))).reshape(1, 2, -1)
    return np.abs(H[0, 0]), np.abs(H[0, 1])


def tustin_errors(d: hinf.HinfDesign) -> tuple[float, np.ndarray]:
    """Largest relative |K| error [%] of the 200 Hz discretization over 0.1-5 Hz; at 20 Hz."""
    Kd = d.discrete(200.0)

    def discrete(f):
        z = np.exp(1j * 2 * np.pi * f * Kd.dt)
        return (Kd.C @ np.linalg.solve(z * np.eye(Kd.nstates) - Kd.A, Kd.B) + Kd.D)[0]

    def continuous(f):
        return np.asarray(d.controller(1j * 2 * np.pi * f)).reshape(2)

    band = np.linspace(0.1, 5.0, 200)
    err = [
        np.abs(np.abs(discrete(f)) - np.abs(continuous(f))) / np.abs(continuous(f)) for f in band
    ]
    at20 = np.abs(np.abs(discrete(20.0)) - np.abs(continuous(20.0))) / np.abs(continuous(20.0))
    return 100 * float(np.max(err)), 100 * at20


def closed_over_open_2hz(d: hinf.HinfDesign, p: Parameters) -> float:
    """|sprung acceleration closed loop / open loop| of the linear model at 2 Hz (road input)."""
    g = linear_model.model("torque", p)
    G = np.asarray(control.ss(g.A, g.B, g.C, g.D)(1j * 2 * np.pi * 2.0)).reshape(4, 2)
    K = np.asarray(d.controller(1j * 2 * np.pi * 2.0)).reshape(1, 2)
    K = K * hinf.effort_unit_factor(d.scheme, p)  # as a rocker-torque controller
    y = [1, 3]  # outputs [v_s, dl_s, dl_t, acc]: the measurements
    u = (K @ G[y, 0]) / (1 - K @ G[y, 1])
    return float(abs((G[3, 0] + G[3, 1] * u[0]) / G[3, 0]))


def main() -> None:
    p = Parameters()
    cases = (
        ("position scheme, default weights", "position", hinf.Weights()),
        ("torque scheme, default weights", "torque", hinf.Weights()),
        ("torque scheme, Weights.paper()", "torque", hinf.Weights.paper()),
    )
    for name, scheme, weights in cases:
        d = hinf.synthesize(scheme, p, weights, "riccati")
        factor = hinf.effort_unit_factor(scheme, p)
        g1, g2 = (factor * g for g in gains(d.controller, BAND_HZ))
        dc1, dc2 = (factor * g for g in gains(d.controller, [1e-4]))
        print(f"{name}:")
        print("  |K| from deflection at 0.1/0.5/2/5/20 Hz [N*m/m]:", np.round(g1, 2))
        print("  |K| from acceleration [N*m/(m/s^2)]:", np.round(g2, 3))
        print(f"  |K| at 1e-4 Hz: {dc1[0]:.3g} / {dc2[0]:.3g}")
        print(
            f"  gamma iteration: reported {d.gamma_reported:.4f}, verified {d.gamma_verified:.4f}"
            f" (peak {d.peak_hz:.3g} Hz)"
        )
        try:
            s = hinf.synthesize(scheme, p, weights, "slycot")
            print(
                f"  SB10AD: reported {s.gamma_reported:.4f}, verified {s.gamma_verified:.4f}, "
                f"min rcond {min(s.rcond):.2g}"
            )
        except (RuntimeError, TimeoutError) as exc:
            print(f"  SB10AD failed: {exc}")
        band, at20 = tustin_errors(d)
        print(f"  Tustin 200 Hz: {band:.2f} % over 0.1-5 Hz; at 20 Hz {np.round(at20, 1)} %")
        print(f"  linear closed/open acceleration at 2 Hz: {closed_over_open_2hz(d, p):.3f}")


if __name__ == "__main__":
    main()
