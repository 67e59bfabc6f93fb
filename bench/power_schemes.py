"""Why does one scheme draw more motoring power than the other? (Table III power rows)

Runs the 2 Hz harmonic road (window [3, 4] s, as `pals table3`) for the torque scheme and the
position scheme at several epsilon, with the default H-inf weights and with the first band-pass
attempt, and prints per run the acceleration RMS, the motoring/generating energy, the mechanical
and copper power, the 2 Hz fundamentals of T_em and omega_HSS and their phase, the gearbox loss
and the motoring energy spent inside the backlash gap. ``--table3-variants``, ``--identify``,
``--retune-epsilon``: the docs/table3-active-gap.md studies. Prints only; nothing is shipped.

    python bench/power_schemes.py [--calibrated FILE.json] [--set NAME=VALUE ...] [--default-only]

``--calibrated``: a parameter file (``pals residual --save-model``, or the Table III calibration);
``--set`` applies on top. What each column is, and what it measured: docs/table3.md, "Why one
scheme draws more motoring power". Patches ``hinf._cached_design`` to swap the weights per run.
"""

from __future__ import annotations

import contextlib
import os
import tempfile

import numpy as np

from analysis.parameters import Parameters
from drake_systems import hinf

FIRST_ATTEMPT = hinf.Weights(
    effort_zero_hz=3.0,
    effort_order=2,
    effort_lowfreq_hz=1.0,
    effort_lowfreq_order=1,
    effort_gain_scale=1.0,
)


@contextlib.contextmanager
def weights_used(w: hinf.Weights):
    # drake_systems.hinf_law.SchemeLaw designs through hinf.design (the cached synthesis)
    original = hinf.design
    hinf.design = lambda scheme, p=None, **kw: original(scheme, p, **{**kw, "weights": w})
    try:
        yield
    finally:
        hinf.design = original


def measure(
    w: hinf.Weights,
    scheme: str,
    epsilon: float | None = None,
    model_file: str | None = None,
    overrides: dict[str, float] | None = None,
) -> dict:
    import drake_systems.controllers  # noqa: F401 - registers the schemes
    from analysis.roads import RoadSpec
    from drake_systems.simulate import SimulationConfig, run_simulation

    overrides = dict(overrides or {})
    if epsilon is not None:
        overrides["epsilon"] = epsilon
    config = SimulationConfig(
        scheme=scheme,
        road=RoadSpec(kind="harmonic"),
        duration_s=4.0,
        overrides=tuple(sorted(overrides.items())),
        model_file=model_file,
    )
    p = config.parameters()
    with weights_used(w):
        r = run_simulation(config)

    def sig(name):
        t, v = r.signal(name)
        m = (t >= 3.0) & (t < 4.0)
        return t[m], v[m]

    t, P = sig("pmsm_power_W")
    dt = float(t[1] - t[0])
    T = sig("electromagnetic_torque_Nm")[1]
    om = sig("hss_speed_rad_s")[1]
    iq = sig("iq_A")[1]
    acc = sig("sprung_acceleration_m_s2")[1]
    p_rocker = sig("rocker_torque_Nm")[1] * sig("rocker_speed_rad_s")[1]
    theta_b = sig("backlash_angle_rad")[1]
    mech = T * om

    def fundamental(x, f=2.0):
        return 2.0 * np.mean(x * np.exp(-2j * np.pi * f * t))

    T1, W1 = fundamental(T), fundamental(om)
    spec = np.abs(np.fft.rfft(iq - iq.mean())) ** 2
    f = np.fft.rfftfreq(len(iq), dt)
    gap = np.abs(theta_b) < 0.98 * p.backlash_half_gap_rad
    mot = P > 0
    return {
        "acc": float(np.sqrt(np.mean(acc**2))),
        "P+": float(np.mean(np.maximum(P, 0))),
        "P-": float(np.mean(np.minimum(P, 0))),
        "mot %": 100.0 * float(mot.mean()),
        "mot-mean": float(P[mot].mean()) if mot.any() else float("nan"),
        "total": float(P.mean()),
        "mech": float(mech.mean()),
        "Cu": float((P - mech).mean()),
        "T1": float(abs(T1)),
        "w1": float(abs(W1)),
        "phase": float(np.degrees(np.angle(T1 / W1))),
        "net": float(0.5 * np.real(T1 * np.conj(W1))),
        "loss": float(mech.mean() - p_rocker.mean()),
        "iq off-2Hz": float(spec[(f < 1.5) | (f >= 2.5)].sum() / spec.sum()),
        "gap E+": float(P[mot & gap].sum() * dt),
        "E+": float(P[mot].sum() * dt),
    }


#: docs/table3-active-gap.md: name -> (weights or None for the default, parameter overrides)
TABLE3_VARIANTS = {
    "baseline": (None, {}),
    "effort gain 1/350 per N*m": (hinf.Weights(effort_gain_scale=1.0), {}),
    "eq. (24) as printed": (hinf.Weights.paper(), {}),
    "epsilon 0.67": (None, {"epsilon": 0.67}),
    "alpha 0.02, same calibration": (None, {"backlash_half_gap_rad": 0.02}),
    "T_rf 0.02 (sensitivity)": (None, {"hss_friction_Nm": 0.02}),
}


def table3_variants(model_file: str, roads=("harmonic", "bump", "sweep"), names=None) -> None:
    """Print each variant's active figures beside the paper's and its goal count."""
    import math
    from pathlib import Path

    from analysis import table3 as t3
    from analysis.paper import TABLE3
    from pals_cli.table3 import run_case

    with tempfile.TemporaryDirectory(prefix="pals-gap-") as tmp:
        passive = {
            c.road: run_case(c, {}, Path(tmp), model_file)
            for c in t3.cases(False, {(r, "passive") for r in roads})
        }
    for name, (w, overrides) in TABLE3_VARIANTS.items():
        if names and name not in names:
            continue
        results = list(passive.values())
        with (
            weights_used(w) if w is not None else contextlib.nullcontext(),
            tempfile.TemporaryDirectory(prefix="pals-gap-") as tmp,
        ):
            for c in t3.cases(False, {(r, s) for r in roads for s in ("torque", "position")}):
                results.append(run_case(c, overrides, Path(tmp), model_file))
        print(f"== {name}")
        by = {(r["case"].road, r["case"].scheme): r["metrics"] for r in results}
        for road in roads:
            for metric, paper in TABLE3[road].items():
                cells = [
                    f"{s} {by[(road, s)][metric]:8.2f} / {paper[s]:7.2f}"
                    for s in ("torque", "position")
                    if math.isfinite(by[(road, s)][metric])
                ]
                print(f"  {road:<9} {metric:<30} " + "   ".join(cells))
        a = t3.paper_agreement(results)  # counts per set of the primary split in a["sets"]
        print(
            f"  within +-15 %: {a['within']}/{a['figures']}, "
            f"orderings kept {a['orderings_kept']}/{a['orderings']}",
            flush=True,
        )


def identify_variant(
    model_file: str, effort_gain_scale: float | None, power: str, candidates: list[str] | None
) -> None:
    """Stage 2 of ``drake_systems.table3_fit`` under other readings (docs/table3-active-gap.md,
    "the hypothesis left"): the H-inf effort gain scaled (a controller reading, not a loss)
    and/or the electrical reading of the PMSM power; then all 9 cases with what it found and
    the counts per set. Prints only; nothing here is shipped."""
    from pathlib import Path

    from analysis import table3 as t3
    from analysis.parameters import load_parameter_file
    from analysis.table3_text import figure_lines
    from drake_systems import table3_fit as F
    from pals_cli.table3 import run_case

    start = Parameters().with_overrides(load_parameter_file(model_file))
    g = effort_gain_scale
    w = hinf.Weights(effort_gain_scale=g, torque_effort_gain_scale=g) if g else None
    engine = "drake" if w is not None else "fast"  # the swapped weights reach the Simulator only
    F.FIT_ENGINE = engine
    with weights_used(w) if w is not None else contextlib.nullcontext():
        p, rep = F.identify_losses(
            start, "primary", power, candidates=candidates, progress=lambda m: print(m, flush=True)
        )
        print(
            f"found {rep['findings']}; cost {rep['cost_before']:.4f} -> {rep['cost_after']:.4f}",
            flush=True,
        )
        changed = {k: v for k, v in p.as_dict().items() if v != Parameters().as_dict()[k]}
        with tempfile.TemporaryDirectory(prefix="pals-gap-") as tmp:
            results = [run_case(c, changed, Path(tmp), engine=engine) for c in t3.cases()]
    if power == "electrical":
        for r in results:
            r["metrics"].update(r["electrical_power"])
    by = {(r["case"].road, r["case"].scheme): r for r in results}
    print("\n".join(figure_lines(by)))
    a = t3.paper_agreement(results)
    print(
        f"calibration {a['sets']['calibration']}, validation {a['sets']['validation']}, orderings "
        f"{a['orderings_kept']}/{a['orderings']} broken {a['broken']}",
        flush=True,
    )


def retune_epsilon(model_file: str, values=tuple(round(0.05 * k, 2) for k in range(1, 21))) -> None:
    """The paper's own tuning rule for epsilon (V.A: "the best ride comfort performance within
    the allowance of the actuator peak current") on a model: the position scheme on the 2 Hz
    harmonic road at each epsilon, its acceleration RMS and peak i_q. Uses no Table III figure."""
    from pathlib import Path

    from analysis import table3 as t3
    from pals_cli.table3 import run_case

    case = next(c for c in t3.cases() if (c.road, c.scheme) == ("harmonic", "position"))
    with tempfile.TemporaryDirectory(prefix="pals-eps-") as tmp:
        for eps in values:
            m = run_case(case, {"epsilon": eps}, Path(tmp), model_file)["metrics"]
            print(
                f"epsilon {eps:5.2f}: accel {m['sprung_acceleration_rms_m_s2']:.3f} m/s^2, "
                f"deflection {m['suspension_deflection_rms_mm']:.2f} mm, "
                f"peak i_q {m['iq_peak_A']:.2f} A",
                flush=True,
            )


#: docs/table3-active-gap.md, "The position chain, link by link": readings of the conversion
#: from the H-inf output dl_TOR* [m] to the drive's LSS angle target [rad]. Each maps
#: (rocker angle theta_RC(dl_s) [rad], beta(dl_s) [m/rad], dl_TOR* [m], epsilon, alpha [rad])
#: to the target; "pals" is ``SchemeLaw.compute``'s.
POSITION_READINGS = {
    "pals": lambda rocker, beta, u, eps, alpha: rocker + u / (eps * beta),
    "no rocker term (absolute angle)": lambda rocker, beta, u, eps, alpha: u / (eps * beta),
    "1/epsilon on the whole angle": lambda rocker, beta, u, eps, alpha: (rocker + u / beta) / eps,
    "dl_TOR sign of eq. (13)": lambda rocker, beta, u, eps, alpha: rocker - u / (eps * beta),
    "dead-zone inverse, no epsilon": lambda rocker, beta, u, eps, alpha: (
        rocker + u / beta + alpha * np.tanh(u / beta / 1e-3)
    ),
}


@contextlib.contextmanager
def position_reading(target):
    """``SchemeLaw.compute`` with the position target from ``target`` (``POSITION_READINGS``)."""
    from analysis.schema import MODE_POSITION
    from drake_systems import hinf_law

    original = hinf_law.SchemeLaw.compute

    def compute(self, x, y):
        if self.scheme != "position":
            return original(self, x, y)
        K = self.controller
        y = np.asarray(y, dtype=float).reshape(2)
        u = float((K.C @ x + K.D @ y)[0])
        beta, rocker = self._geometry_terms(float(y[0]))
        angle = target(rocker, beta, u, self.epsilon, self.p.backlash_half_gap_rad)
        torque = self.p.lss_stiffness_Nm_per_rad * u / beta
        command = np.array([MODE_POSITION, 0.0, angle])
        return K.A @ x + K.B @ y, command, np.array([u, torque, angle])

    hinf_law.SchemeLaw.compute = compute
    try:
        yield
    finally:
        hinf_law.SchemeLaw.compute = original


def chain_figures(scheme: str, road: str, p: Parameters) -> dict:
    """One Table III case on the fast engine with the law in Python (so that a patched law or
    weights act): its figures and the paper's qualitative checks (docs/table3-active-gap.md)."""
    from dataclasses import replace

    from analysis.metrics import airgap_power_metrics, speed_metrics, sweep_local_overshoot_percent
    from analysis.roads import RoadSpec
    from analysis.schema import TOPICS_BY_NAME
    from analysis.table3 import cases
    from drake_systems import fast_engine

    case = next(c for c in cases() if (c.road, c.scheme) == (road, scheme))
    spec = RoadSpec(kind=road)
    if road == "sweep":
        spec = replace(spec, sweep_duration_s=case.sweep_duration_s)
    prepared = fast_engine.prepare(p, scheme, False)
    topics, _ = fast_engine.simulate_fast(
        p, spec, scheme, case.duration_s, prepared=prepared, compiled_law=False
    )
    signals = {
        n: (t, v[:, i])
        for topic, (t, v) in topics.items()
        for i, n in enumerate(TOPICS_BY_NAME[topic].signal_names)
    }
    t = signals["iq_A"][0]
    w0, w1 = case.window_s
    m = (t >= w0 - 1e-9) & (t <= w1 + 1e-9)
    cut = {n: v[m] for n, (_, v) in signals.items()}
    iq = signals["iq_A"][1]
    limit = 0.98 * p.current_limit_peak_A
    out = {
        "acc": float(np.std(cut["sprung_acceleration_m_s2"])),
        "defl": 1e3 * float(np.std(cut["suspension_deflection_m"])),
        **airgap_power_metrics(cut["electromagnetic_torque_Nm"], cut["hss_speed_rad_s"]),
        "iq peak": float(np.max(np.abs(cut["iq_A"]))),
        "T_em rms": float(np.sqrt(np.mean(cut["electromagnetic_torque_Nm"] ** 2))),
        "w rms": float(np.sqrt(np.mean(cut["hss_speed_rad_s"] ** 2))),
        "overshoot": speed_metrics(cut["hss_speed_rad_s"])["hss_speed_overshoot_percent"],
        "iq track": float(np.sqrt(np.mean((cut["iq_A"] - cut["iq_ref_A"]) ** 2))),
    }
    if road == "sweep":
        hit = np.nonzero(np.abs(iq) >= limit)[0]
        out["sat Hz"] = 2.5 * float(t[hit[0]]) / case.sweep_duration_s if len(hit) else 0.0
        out["local os"] = sweep_local_overshoot_percent(
            t, signals["hss_speed_rad_s"][1], case.sweep_duration_s
        )
    return out


CHAIN_COLUMNS = {
    "acc": "acc",
    "defl": "defl",
    "power_motoring_mean_W": "P mot",
    "power_generating_mean_W": "P gen",
    "power_total_mean_W": "P tot",
    "power_motoring_peak_W": "P peak",
    "iq peak": "iq peak",
    "T_em rms": "T_em rms",
    "w rms": "w rms",
    "overshoot": "os %",
    "iq track": "iq trk",
    "sat Hz": "sat Hz",
    "local os": "loc os",
}


def print_chain_row(label: str, m: dict) -> None:
    cells = [f"{CHAIN_COLUMNS[k]} {m[k]:.3g}" for k in CHAIN_COLUMNS if k in m]
    print(f"{label:<48} " + ", ".join(cells), flush=True)


def position_readings(model_file: str, roads, overrides: dict[str, float]) -> None:
    """Every ``POSITION_READINGS`` entry on ``roads``, beside the torque scheme, on the model."""
    from analysis.parameters import load_parameter_file

    p = Parameters().with_overrides({**load_parameter_file(model_file), **overrides})
    for road in roads:
        print_chain_row(f"{road} torque", chain_figures("torque", road, p))
        for name, target in POSITION_READINGS.items():
            with position_reading(target):
                print_chain_row(f"{road} position: {name}", chain_figures("position", road, p))


def alpha_scan(model_file: str, roads, overrides: dict[str, float], alphas) -> None:
    """Both active schemes at each backlash half gap [rad], the rest of the model as it is."""
    from analysis.parameters import load_parameter_file

    base = {**load_parameter_file(model_file), **overrides}
    for a in alphas:
        p = Parameters().with_overrides({**base, "backlash_half_gap_rad": a})
        for road in roads:
            for scheme in ("torque", "position"):
                print_chain_row(f"alpha {a:g} {road} {scheme}", chain_figures(scheme, road, p))


def main(argv: list[str]) -> None:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calibrated", default=None, metavar="FILE.json")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="NAME=VALUE")
    ap.add_argument("--default-only", action="store_true", help="only the default weights")
    ap.add_argument(
        "--table3-variants", action="store_true", help="docs/table3-active-gap.md variants"
    )
    ap.add_argument("--roads", default="harmonic,bump,sweep", help="with --table3-variants")
    ap.add_argument(
        "--variant", action="append", default=None, help="with --table3-variants: only these"
    )
    ap.add_argument(
        "--identify", action="store_true", help="stage 2 under another reading (needs --calibrated)"
    )
    ap.add_argument("--effort-gain-scale", type=float, default=None, help="with --identify")
    ap.add_argument(
        "--power",
        default="mechanical",
        choices=("mechanical", "electrical"),
        help="with --identify",
    )
    ap.add_argument("--candidates", default=None, help="with --identify: comma-separated")
    ap.add_argument(
        "--retune-epsilon",
        action="store_true",
        help="epsilon by the paper's tuning rule on --calibrated FILE",
    )
    ap.add_argument(
        "--position-readings",
        action="store_true",
        help="the position chain's readings on --calibrated FILE, all roads (--roads)",
    )
    ap.add_argument(
        "--alpha-scan",
        default=None,
        metavar="A,B,...",
        help="both active schemes at these backlash half gaps [rad] on --calibrated FILE",
    )
    args = ap.parse_args(argv)
    sets = {k: float(v) for k, v in (item.split("=", 1) for item in args.sets)}
    if args.position_readings or args.alpha_scan:
        if not args.calibrated:
            ap.error("--position-readings and --alpha-scan need --calibrated FILE.json")
        roads = tuple(args.roads.split(","))
        if args.position_readings:
            position_readings(args.calibrated, roads, sets)
        else:
            alphas = [float(a) for a in args.alpha_scan.split(",")]
            alpha_scan(args.calibrated, roads, sets, alphas)
        return
    if args.retune_epsilon:
        retune_epsilon(args.calibrated)
        return
    if args.identify:
        identify_variant(
            args.calibrated,
            args.effort_gain_scale,
            args.power,
            args.candidates.split(",") if args.candidates else None,
        )
        return
    overrides = {k: float(v) for k, v in (item.split("=", 1) for item in args.sets)}
    os.environ.setdefault("PALS_CACHE_DIR", tempfile.mkdtemp(prefix="pals-power-"))
    if args.table3_variants:
        if not args.calibrated:
            ap.error("--table3-variants needs --calibrated FILE.json")
        table3_variants(args.calibrated, tuple(args.roads.split(",")), args.variant)
        return
    cols = [
        "acc",
        "P+",
        "P-",
        "mot %",
        "mot-mean",
        "total",
        "mech",
        "Cu",
        "T1",
        "w1",
        "phase",
        "net",
        "loss",
        "iq off-2Hz",
        "gap E+",
        "E+",
    ]
    print(f"{'weights / scheme':<30}" + "".join(f"{c:>11}" for c in cols))
    runs = [("default", hinf.Weights())]
    if not args.default_only:
        runs.insert(0, ("first attempt (1/350)", FIRST_ATTEMPT))
    for name, w in runs:
        for scheme, eps in (
            ("torque", None),
            ("position", 0.5),
            ("position", 0.67),
            ("position", 1.0),
        ):
            m = measure(w, scheme, eps, args.calibrated, overrides)
            label = f"{name} {scheme}" + ("" if eps is None else f" e={eps:g}")
            print(f"{label:<30}" + "".join(f"{m[c]:>11.3g}" for c in cols))


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
