"""Wall time of the full 9-case `pals table3` (goal: <= 60 s on this machine).

Prints each case's simulated duration, wall time and real-time factor, the total, and the ratio
to the 60 s goal. Also the H-inf synthesis time without and with the cache. No assertions.
``--calibrated``: instead, the whole ``pals table3 --calibrated`` process twice in an empty
cache directory (cold: H-inf synthesis and engines; then cached), wall and CPU time each (goal
<= 30 s cold, <= 10 s cached).

``--split2``: the 9 cases with the check split's model (the shipped model's report, "split2"),
counted on that split (calibration: the harmonic road; validation: bump and sweep).
``--levers``: the position scheme's deflection under each lever of docs/table3-active-gap.md
("What sets the position scheme's deflection"), with the calibration cost each would have.

    python bench/bench_table3.py [--quick] [--calibrated] [--split2] [--levers]
"""

from __future__ import annotations

import os
import sys
import tempfile
import time

from pals_cli.table3 import run_table3


def calibrated_process(quick: bool) -> None:
    import resource
    import subprocess

    cmd = [sys.executable, "-m", "pals_cli.main", "table3", "--calibrated", "--json"]
    cmd += ["--quick"] if quick else []
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "PALS_CACHE_DIR": cache}
        for label in ("cold", "cached"):
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.perf_counter()
            subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
            wall = time.perf_counter() - t0
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
            print(
                f"pals table3 --calibrated{' --quick' if quick else ''}, {label}: "
                f"wall {wall:.1f} s, CPU {cpu:.1f} s"
            )


def split2() -> None:
    import json
    from pathlib import Path

    from analysis import table3 as t3
    from analysis.table3_text import figure_lines
    from pals_cli.model import model_path

    doc = json.loads(Path(model_path("calibrated")).read_text())
    values = doc["report"]["split2"]["model"]
    results = run_table3(values)
    by = {(r["case"].road, r["case"].scheme): r for r in results}
    print(f"check split model {values}")
    print("\n".join(figure_lines(by, split="harmonic")))
    for split in ("harmonic", "primary"):
        a = t3.paper_agreement(results, split=split)
        print(
            f"{split}: calibration {a['sets']['calibration']}, "
            f"validation {a['sets']['validation']}, "
            f"orderings {a['orderings_kept']}/{a['orderings']}, broken {a['broken']}"
        )


class _DelayedLaw:
    """A scheme's law whose measurements arrive ``n`` SYNC periods late: on both paths (the
    H-inf input and the position target's rocker term) or on the H-inf input only."""

    def __init__(self, law, n: int, both: bool):
        import collections

        import numpy as np

        self.law, self.n, self.both = law, n, both
        self.buffer = collections.deque([np.zeros(2)] * n, maxlen=n)

    def __getattr__(self, name):
        return getattr(self.law, name)

    def compute(self, x, y):
        import numpy as np

        # a copy: the engine passes one array it refills at every SYNC
        y = np.array(y, dtype=float).reshape(2)
        late = self.buffer[0]
        self.buffer.append(y)
        if self.both or self.law.scheme == "torque":
            return self.law.compute(x, late)
        x_next, command, control_ = self.law.compute(x, late)
        target = self.law.lss_angle_target_rad(float(y[0]), float(control_[0]))
        command[2] = control_[2] = target
        return x_next, command, control_


def lever_figures(p_plant, p_law, scheme: str, road: str, delay: int = 0, both: bool = True):
    """One Table III case on the fast engine with the law in Python: the plant of ``p_plant``,
    the law built from ``p_law`` (the controller's estimates), ``delay`` SYNC periods of
    measurement latency. Returns the Table III figures and the peak |i_q| [A]."""
    from dataclasses import replace

    import numpy as np

    from analysis.metrics import airgap_power_metrics
    from analysis.roads import RoadSpec
    from analysis.schema import TOPICS_BY_NAME
    from analysis.table3 import cases
    from drake_systems import fast_engine
    from drake_systems.hinf_law import SchemeLaw

    case = next(c for c in cases() if (c.road, c.scheme) == (road, scheme))
    spec = RoadSpec(kind=road)
    if road == "sweep":
        spec = replace(spec, sweep_duration_s=case.sweep_duration_s)
    prepared = fast_engine.prepare(p_plant, scheme, False)
    law = SchemeLaw(scheme, p_law)
    if delay:
        law = _DelayedLaw(law, delay, both)
    prepared = fast_engine.Prepared(prepared.module, prepared.layout, prepared.q, law)
    topics, _ = fast_engine.simulate_fast(
        p_plant, spec, scheme, case.duration_s, prepared=prepared, compiled_law=False
    )
    sig = {
        n: v[:, i]
        for topic, (t, v) in topics.items()
        for i, n in enumerate(TOPICS_BY_NAME[topic].signal_names)
    }
    t = topics["/actuator/drive"][0]
    m = (t >= case.window_s[0] - 1e-9) & (t <= case.window_s[1] + 1e-9)
    out = airgap_power_metrics(sig["electromagnetic_torque_Nm"][m], sig["hss_speed_rad_s"][m])
    out["sprung_acceleration_rms_m_s2"] = float(np.std(sig["sprung_acceleration_m_s2"][m]))
    out["suspension_deflection_rms_mm"] = 1e3 * float(np.std(sig["suspension_deflection_m"][m]))
    out["iq_peak_A"] = float(np.max(np.abs(sig["iq_A"][m])))
    return out


def levers() -> None:
    """The position scheme's deflection on the three roads under each lever, beside the torque
    scheme's harmonic figures and the primary split's calibration cost of the lever (the
    passive-stage effects refitted, as stage 2 does): which of them the calibration set sees."""
    import json
    from pathlib import Path

    from analysis.paper import TABLE3
    from analysis.parameters import Parameters
    from drake_systems.table3_fit import SplitObjective
    from pals_cli.model import model_path

    doc = json.loads(Path(model_path("calibrated")).read_text())
    shipped = Parameters().with_overrides(doc["parameters"])
    gearbox = next(
        c["parameters"]
        for c in doc["report"]["stage2"]["candidates"]
        if c["effect"] == "gearbox_efficiency_per_direction" and c["round"] == 1
    )
    k0, kp0 = shipped.lss_stiffness_Nm_per_rad, shipped.position_kp_rad_s_per_rad
    gap, k_lss, kp = (
        "backlash_half_gap_rad",
        "lss_stiffness_Nm_per_rad",
        "position_kp_rad_s_per_rad",
    )
    fsus = "suspension_friction_N"
    obj = SplitObjective("primary")

    def row(label, plant=None, law=None, delay=0, both=True, refit="both"):
        # plant overrides, law-only overrides, measurement latency [SYNC periods] and where it
        # acts, which passive-stage effects are refitted to the passive figures: "both" (as
        # stage 2 does), "T_rf" (the suspension friction held) or None
        return label, plant or {}, law or {}, delay, both, refit

    def refit_rotor_friction(p):
        from scipy.optimize import least_squares

        def p_of(x):
            return p.with_overrides({"hss_friction_Nm": float(min(max(x[0], 0.0), 1.5))})

        res = least_squares(
            lambda x: obj.passive_residual(p_of(x)),
            [p.hss_friction_Nm],
            bounds=([0.0], [1.5]),
            x_scale=[0.05],
            diff_step=1e-3,
            max_nfev=30,
        )
        return p_of(res.x)

    rows = [
        row("shipped"),
        row("no gap (alpha 1e-5 rad), epsilon 1", {gap: 1e-5}, {"epsilon": 1.0}),
        row("the same, shipped friction", {gap: 1e-5}, {"epsilon": 1.0}, refit=None),
        row("alpha 0.005 rad", {gap: 0.005}),
        row("alpha 0.005 rad, shipped friction", {gap: 0.005}, refit=None),
        row("alpha 0.0075 rad", {gap: 0.0075}),
        row("alpha 0.0134 rad", {gap: 0.0134}),
        row("suspension friction 250 N, T_rf refitted", {fsus: 250.0}, refit="T_rf"),
        row("suspension friction 350 N, T_rf refitted", {fsus: 350.0}, refit="T_rf"),
        row("suspension friction 350 N, shipped T_rf", {fsus: 350.0}, refit=None),
        row("plant k_LSS x0.7, law 3300", {k_lss: 0.7 * k0}, {k_lss: k0}),
        row("plant k_LSS x1.5, law 3300", {k_lss: 1.5 * k0}, {k_lss: k0}),
        row("epsilon 0.4", law={"epsilon": 0.4}),
        row("epsilon 0.7", law={"epsilon": 0.7}),
        row("position P gain x0.5", {kp: 0.5 * kp0}),
        row("position P gain x2", {kp: 2.0 * kp0}),
        row("latency 1 SYNC, both paths", delay=1),
        row("latency 2 SYNC, both paths", delay=2),
        row("latency 2 SYNC, H-inf input only", delay=2, both=False),
        row("eta per direction (round 1), K_e 1", {**gearbox, "torque_constant_ratio": 1.0}),
    ]
    harmonic = TABLE3["harmonic"]
    print(
        "lever | f_sus, T_rf | calibration cost | torque harm. mot / tot [W] | "
        "defl harm./bump/sweep [mm], torque ; position | position accel [m/s^2] | "
        "position harm. mot/gen/tot [W] | position sweep i_q peak"
    )
    for label, plant, law_only, delay, both, refit in rows:
        p_plant = shipped.with_overrides(plant)
        if refit == "both":
            p_plant = obj.refit_passive(p_plant)
        elif refit == "T_rf":
            p_plant = refit_rotor_friction(p_plant)
        p_law = p_plant.with_overrides(law_only)
        cal = list(obj.passive_residual(p_plant))
        tq = {r: lever_figures(p_plant, p_law, "torque", r, delay, both) for r in TABLE3}
        pos = {r: lever_figures(p_plant, p_law, "position", r, delay, both) for r in TABLE3}
        h = tq["harmonic"]
        cal += [(h[m] - ref["torque"]) / abs(ref["torque"]) for m, ref in harmonic.items()]

        def cells(figs, metric, fmt=".2f"):
            return " / ".join(f"{figs[r][metric]:{fmt}}" for r in TABLE3)

        defl = "suspension_deflection_rms_mm"
        print(
            f"{label} | {p_plant.suspension_friction_N:.0f} N, {p_plant.hss_friction_Nm:.3f} N*m | "
            f"{sum(c * c for c in cal):.3f} | "
            f"{h['power_motoring_mean_W']:.1f} / {h['power_total_mean_W']:.1f} | "
            f"{cells(tq, defl)} ; {cells(pos, defl)} | "
            f"{cells(pos, 'sprung_acceleration_rms_m_s2')} | "
            + " / ".join(
                f"{pos['harmonic'][m]:.1f}"
                for m in ("power_motoring_mean_W", "power_generating_mean_W", "power_total_mean_W")
            )
            + f" | {pos['sweep']['iq_peak_A']:.2f} A",
            flush=True,
        )


def main() -> None:
    quick = "--quick" in sys.argv
    if "--levers" in sys.argv:
        levers()
        return
    if "--split2" in sys.argv:
        split2()
        return
    if "--calibrated" in sys.argv:
        calibrated_process(quick)
        return
    with tempfile.TemporaryDirectory() as cache:
        os.environ["PALS_CACHE_DIR"] = cache
        from drake_systems import hinf

        t0 = time.perf_counter()
        hinf.design("torque"), hinf.design("position")
        t1 = time.perf_counter()
        hinf.design("torque"), hinf.design("position")
        t2 = time.perf_counter()
        print(
            f"H-inf synthesis + verification, both schemes: {t1 - t0:.2f} s; "
            f"from the cache: {t2 - t1:.3f} s"
        )
        t0 = time.perf_counter()
        results = run_table3(quick=quick)
        total = time.perf_counter() - t0
    for r in results:
        c = r["case"]
        print(
            f"{c.road:<9} {c.scheme:<9} {c.duration_s:6.1f} s simulated in {r['wall_s']:7.2f} s "
            f"({c.duration_s / r['wall_s']:6.2f}x real time)"
        )
    print(
        f"total {total:.1f} s for {'quick' if quick else 'full'} table3; "
        f"ratio to the 60 s goal: {total / 60.0:.2f}"
    )


if __name__ == "__main__":
    main()
