"""``pals model --controller``: the H-inf controllers' gains and the backlash epsilon.

Prints, for the torque and position schemes, the synthesis result (gamma claimed by the
routine vs the norm of our own closed loop) and |K| at 0.1/0.5/2/5/20 Hz from each measurement
(the band-pass of Section IV.A); with ``--figures DIR`` writes ``DIR/controller_bode.png`` and
``DIR/epsilon.png``.
"""

from __future__ import annotations

import math

SCHEMES = ("torque", "position")
OUTPUT_UNIT = {"torque": "N*m", "position": "m"}


def controller_document(overrides: dict[str, float]) -> dict:
    from analysis.parameters import Parameters
    from drake_systems import backlash_df, hinf

    p = Parameters().with_overrides(overrides)
    doc: dict = {"schemes": {}}
    for scheme in SCHEMES:
        d = hinf.design(scheme, p)
        doc["schemes"][scheme] = {
            "output": "rocker_torque_ref_Nm" if scheme == "torque" else "dl_tor_ref_m",
            "output_unit": OUTPUT_UNIT[scheme],
            "method": d.method,
            "gamma_reported": d.gamma_reported,
            "gamma_verified": d.gamma_verified,
            "peak_hz": d.peak_hz,
            "closed_loop_stable": d.closed_loop_stable,
            "states": int(d.controller.nstates),
            "gains": hinf.band_gains(d.controller),
            "notes": list(d.notes),
        }
    lo, hi = backlash_df.a_over_alpha_from_current(p)
    doc["epsilon"] = {
        "applied": backlash_df.epsilon(p),
        "a_over_alpha_interval": [lo, hi],
        "describing_function_interval": [
            backlash_df.epsilon_closed_form(lo),
            backlash_df.epsilon_closed_form(hi),
        ],
        "table": backlash_df.epsilon_table(),
    }
    return doc


def render_text(doc: dict) -> str:
    lines = [
        "H-inf controllers (u = K y; y1 = suspension deflection [m], y2 = sprung acceleration "
        "[m/s^2])"
    ]
    for scheme, s in doc["schemes"].items():
        unit = s["output_unit"]
        lines.append(
            f"\n{scheme} scheme: output {s['output']} [{unit}], {s['states']} states, method "
            f"{s['method']}; "
            f"gamma reported {s['gamma_reported']:.4f}, verified closed-loop norm "
            f"{s['gamma_verified']:.4f} "
            f"at {s['peak_hz']:.2f} Hz, stable={s['closed_loop_stable']}"
        )
        g = s["gains"]
        lines.append(f"  {'frequency [Hz]':<34}" + "".join(f"{f:>11g}" for f in g["frequency_hz"]))
        lines.append(
            f"  {'|K| from deflection [' + unit + '/m]':<34}"
            + "".join(f"{v:>11.4g}" for v in g["from_suspension_deflection"])
        )
        lines.append(
            f"  {'|K| from acceleration [' + unit + '/(m/s^2)]':<34}"
            + "".join(f"{v:>11.4g}" for v in g["from_sprung_acceleration"])
        )
        for note in s["notes"]:
            lines.append(f"  note: {note}")
    e = doc["epsilon"]
    lo, hi = e["a_over_alpha_interval"]
    dlo, dhi = e["describing_function_interval"]
    lines.append(
        f"\nbacklash compensation: epsilon applied = {e['applied']:g} (hand-tuned on the rig; "
        "--set epsilon=...)"
    )
    lines.append(
        f"  eq. (30): A/alpha in [{lo:.2f}, {hi:.2f}] -> describing function epsilon in "
        f"[{dlo:.3f}, {dhi:.3f}]"
    )
    lines.append("  A/alpha " + " ".join(f"{r['a_over_alpha']:>6g}" for r in e["table"]))
    lines.append("  epsilon " + " ".join(f"{r['epsilon_closed_form']:>6.3f}" for r in e["table"]))
    return "\n".join(lines)


def write_figures(overrides: dict[str, float], directory: str) -> list[str]:
    import numpy as np

    from analysis.control_figures import controller_bode_figure, epsilon_figure
    from analysis.parameters import Parameters
    from drake_systems import backlash_df, hinf

    p = Parameters().with_overrides(overrides)
    f = np.logspace(-2, 2, 400)
    responses = {}
    for scheme in SCHEMES:
        K = hinf.design(scheme, p).controller
        H = np.asarray(K(1j * 2 * math.pi * f)).reshape(1, 2, -1)
        unit = OUTPUT_UNIT[scheme]
        responses[scheme] = {
            f"from deflection [{unit}/m]": H[0, 0],
            f"from acceleration [{unit}/(m/s^2)]": H[0, 1],
        }
    out = [controller_bode_figure(f, responses, f"{directory}/controller_bode.png")]
    r = np.linspace(1.0, 10.0, 300)
    out.append(
        epsilon_figure(
            r,
            backlash_df.epsilon_closed_form(r),
            f"{directory}/epsilon.png",
            tuned=backlash_df.epsilon(p),
            interval=backlash_df.a_over_alpha_from_current(p),
        )
    )
    return out
