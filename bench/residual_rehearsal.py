"""Rehearsal: ``pals residual`` on nine logs of an independent model, like the nine unseen ones.

The logs come from ``tests/residual_input_logs.py`` (a linear-equivalent quarter car, the
paper's actuator chain, a first-order current loop, a velocity-feedback torque controller,
noise, the schema's quantization, candump -L at 200 Hz), 50 s of the 0 -> 2.5 Hz sweep road.
Each hides one effect or none; the real CLI (``pals residual LOG --json``, one process per log)
judges each by bench/bench_residual.py's rules. How the logs differ from the corpus's, the
table and the diagnoses: docs/residual-rehearsal.md.

    python bench/residual_rehearsal.py [--out DIR] [--jobs 1] [--only NAME,...] [--list] [--json]

Logs are cached in DIR (rebuilt when their case or the generator changes); the results
document is written to DIR/rehearsal_results.json and each run's JSON to DIR/NAME.json.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))

import bench_residual as BR  # noqa: E402
import residual_input_logs as L  # noqa: E402

DURATION_S = 50.0
RATE_HZ = 200.0
DELAY = "sensor.sprung_acceleration_m_s2.delay_s"

#: name -> (effect or None, true parameters, simulate() options beyond the sweep)
CASES: dict[str, tuple[str | None, dict, dict]] = {
    "clean": (None, {}, {"seed": 11}),
    "rail_friction": ("rail_friction", {"rail_friction_N": 90.0}, {"seed": 12}),
    # rebound c(1 + a) = 1.5 x compression c(1 - a): a = 0.2 (analysis/parameters.py)
    "damper_asymmetry": ("damper_asymmetry", {"strut_damping_asymmetry": 0.2}, {"seed": 13}),
    "suspension_friction": (
        "suspension_friction",
        {"suspension_friction_N": 250.0},
        {"seed": 14},
    ),
    "sensor_delay": ("sensor_delay", {DELAY: 0.006}, {"seed": 15}),
    "hss_friction": ("hss_friction", {"hss_friction_Nm": 0.03}, {"seed": 16}),
    "hss_friction-mismatch": (
        "hss_friction",
        {"hss_friction_Nm": 0.03},
        {"seed": 17, "mismatch_seed": 7},
    ),
    "hss_friction-seed": ("hss_friction", {"hss_friction_Nm": 0.03}, {"seed": 18}),
    "hss_friction-phase": (
        "hss_friction",
        {"hss_friction_Nm": 0.03},
        {"seed": 19, "sweep_phase_rad": 1.3},
    ),
}


def _simulate_kwargs(params: dict, options: dict) -> dict:
    opts = dict(options)
    mseed = opts.pop("mismatch_seed", None)
    plant = {k: v for k, v in params.items() if not k.startswith("sensor.")}
    return dict(
        plant=plant,
        sweep=True,
        excitation=False,
        mismatch=L.random_mismatch(mseed) if mseed is not None else {},
        accel_delay_s=params.get(DELAY, 0.0),
        **opts,
    )


def _key(name: str) -> str:
    """Hash of the case and of the generator's source: a changed one is rebuilt."""
    src = (ROOT / "tests" / "residual_input_logs.py").read_bytes()
    case = json.dumps([name, CASES[name][0], CASES[name][1], CASES[name][2]], sort_keys=True)
    return hashlib.sha256(src + case.encode()).hexdigest()[:16]


def entry_of(name: str, out: Path) -> dict:
    """The manifest entry of one case (bench_residual.judge's fields)."""
    effect, params, options = CASES[name]
    from analysis.parameters import Parameters

    d0 = Parameters()
    declared = {k: (0.0 if k.startswith("sensor.") else getattr(d0, k)) for k in params}
    kw = _simulate_kwargs(params, options)
    return {
        "name": name,
        "path": str(out / f"{name}.log"),
        "format": "candump",
        "family": "rehearsal",
        "road": "sweep",
        "duration_s": DURATION_S,
        "effect": effect,
        "parameters": params,
        "declared": declared,
        "seed": options.get("seed"),
        "mismatch": kw["mismatch"],
        "options": {k: v for k, v in options.items() if k != "seed"},
        "key": _key(name),
    }


def build(name: str, out: Path) -> dict:
    """The log of case ``name`` in ``out`` (kept when its key is unchanged)."""
    entry = entry_of(name, out)
    meta = out / f"{name}.case.json"
    if Path(entry["path"]).exists() and meta.exists():
        if json.loads(meta.read_text()).get("key") == entry["key"]:
            return entry
    effect, params, options = CASES[name]
    sig = L.simulate(DURATION_S, RATE_HZ, **_simulate_kwargs(params, options))
    L.write(L.bus(sig), Path(entry["path"]))
    meta.write_text(json.dumps(entry, indent=1))
    return entry


def _table(rows: list[dict]) -> None:
    BR.print_rows(rows)
    print()
    print(f"right: {sum(r['right'] for r in rows)} of {len(rows)}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="pals residual on the nine rehearsal logs")
    ap.add_argument("--out", default="/tmp/pals_rehearsal", help="directory of the logs")
    ap.add_argument("--jobs", type=int, default=1, help="CLI runs at once (1 or 2)")
    ap.add_argument("--only", default="", help="comma-separated case names")
    ap.add_argument("--list", action="store_true", help="list the cases and exit")
    ap.add_argument("--json", action="store_true", help="print the results document as JSON")
    ap.add_argument("--timeout", type=float, default=BR.DEFAULT_TIMEOUT_S, help="s per run")
    args = ap.parse_args(argv)
    if args.list:
        for name, (effect, params, options) in CASES.items():
            print(f"{name:<22s} {effect or 'clean':<20s} {params} {options}")
        return 0
    only = [n for n in args.only.split(",") if n]
    unknown = [n for n in only if n not in CASES]
    if unknown:
        print(f"error: unknown case {', '.join(unknown)} (see --list)", file=sys.stderr)
        return 2
    if args.jobs < 1:
        print("error: --jobs must be at least 1", file=sys.stderr)
        return 2
    say = (lambda m: print(m, file=sys.stderr, flush=True)) if args.json else print
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    names = only or list(CASES)
    t0 = time.perf_counter()
    entries = []
    for name in names:
        entries.append(build(name, out))
        say(f"log {name}: {entries[-1]['path']}")

    def one(entry):
        run = BR.run_cli(entry["path"], args.timeout)
        if "result" in run:
            (out / f"{entry['name']}.json").write_text(json.dumps(run["result"], indent=1))
        row = BR.judge(entry, run)
        row["load_average_1min"] = os.getloadavg()[0]
        say(f"{entry['name']}: {'right' if row['right'] else 'not right'} ({row['cpu_s']:.0f} s)")
        return row

    with ThreadPoolExecutor(max_workers=min(args.jobs, 2)) as pool:
        rows = list(pool.map(one, entries))
    doc = {
        "logs": rows,
        "right": sum(r["right"] for r in rows),
        "of": len(rows),
        "bench_wall_s": time.perf_counter() - t0,
        "load_average": os.getloadavg(),
    }
    if not only:
        (out / "rehearsal_results.json").write_text(json.dumps(doc, indent=1))
    if args.json:
        print(json.dumps(doc, indent=1))
    else:
        print()
        _table(rows)
        load = ", ".join(f"{x:.1f}" for x in doc["load_average"])
        print(f"load average (1, 5, 15 min) at the end: {load}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
