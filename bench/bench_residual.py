"""Benchmark: ``pals residual`` on the corpus of logs the replay did not make
(bench/residual_corpus.py).

Runs the real CLI, ``pals residual LOG --json`` (a whole process per log, at most 2 at once), on
every log of the corpus (generated first where missing or stale) and prints the confusion table
and the summary against the goals: >= 90 % of the effect logs *right* (named first, the value
within +-25 % of the true value, the error cut by >= 60 %, nothing spurious, never worse), 0
findings on clean logs, <= 30 s wall per 50 s log. The rules in full: docs/residual.md.

    python bench/bench_residual.py [--corpus DIR] [--quick] [--jobs 2] [--only NAME,...] [--json]

``--json`` prints the results document (summary and per-log rows) instead of the table; it is
also written to ``DIR/bench_results.json`` (``--quick``: ``bench_results_quick.json``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT))

import residual_corpus as RC  # noqa: E402

GOAL_RIGHT = 0.90
GOAL_MAGNITUDE = 0.25
GOAL_CUT = 0.60
GOAL_WALL_PER_50S = 30.0
DEFAULT_TIMEOUT_S = 900.0


def run_cli(log_path: str, timeout_s: float = DEFAULT_TIMEOUT_S) -> dict:
    """``pals residual LOG --json`` as a user runs it: exit code, the JSON, wall and CPU time
    [s]."""
    cmd = [sys.executable, "-m", "pals_cli.main", "residual", str(log_path), "--json"]
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=out, stderr=err, cwd=ROOT)
        deadline = t0 + timeout_s
        status, usage, timed_out = None, None, False
        while status is None:
            pid, st, ru = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                status, usage = st, ru
                break
            if time.perf_counter() > deadline:
                proc.kill()
                _, status, usage = os.wait4(proc.pid, 0)
                timed_out = True
                break
            time.sleep(0.05)
        proc.returncode = os.waitstatus_to_exitcode(status)
        wall = time.perf_counter() - t0
        out.seek(0)
        err.seek(0)
        stdout, stderr = out.read().decode(errors="replace"), err.read().decode(errors="replace")
    row = {
        "returncode": proc.returncode,
        "wall_s": wall,
        "cpu_s": usage.ru_utime + usage.ru_stime,
        "timed_out": timed_out,
        "stderr_tail": stderr.strip().splitlines()[-3:] if stderr.strip() else [],
    }
    if proc.returncode == 0:
        try:
            row["result"] = json.loads(stdout)
        except ValueError:
            row["returncode"] = -1
            row["stderr_tail"].append("stdout is not JSON")
    return row


def _magnitude_error(found: float | None, true: float) -> float | None:
    """The fitted value against the true value, relative (the rule of the goal)."""
    if found is None or not math.isfinite(found) or not true:
        return None
    return (found - true) / true


def _departure_error(found: float | None, true: float, declared: float) -> float | None:
    """The fitted departure from the declared value against the true departure, relative."""
    if found is None or not math.isfinite(found):
        return None
    size = true - declared
    return (found - declared) / size - 1.0 if size else None


def rejudge(row: dict) -> dict:
    """A saved row judged again by this bench's rules (``--results``): the magnitude from the
    row's found and true values, and the right verdict with it."""
    if not row.get("ok") or row.get("effect") is None:
        return row
    row = dict(row)
    (true,) = row["true"].values()
    row["magnitude_error"] = _magnitude_error(row.get("found"), true)
    row["magnitude_ok"] = (
        row["magnitude_error"] is not None and abs(row["magnitude_error"]) <= GOAL_MAGNITUDE
    )
    row["right"] = bool(
        row.get("named_first")
        and row["magnitude_ok"]
        and row.get("cut_ok")
        and not row.get("spurious")
        and row.get("never_worse")
    )
    return row


def judge(entry: dict, run: dict) -> dict:
    """One confusion-table row: the manifest's truth against what ``pals residual`` said."""
    row = {
        "name": entry["name"],
        "family": entry["family"],
        "road": entry["road"],
        "format": entry["format"],
        "duration_s": entry["duration_s"],
        "effect": entry["effect"],
        "true": entry["parameters"],
        "wall_s": run["wall_s"],
        "cpu_s": run["cpu_s"],
        "ok": run["returncode"] == 0,
    }
    if not row["ok"]:
        row.update(
            error="timed out"
            if run["timed_out"]
            else f"exit {run['returncode']}: " + " | ".join(run["stderr_tail"]),
            right=False,
            never_worse=None,
            findings=[],
        )
        return row
    res = run["result"]
    findings = res.get("findings") or []
    before, after = res.get("error_before"), res.get("error_after")
    row.update(
        error_before=before,
        error_after=after,
        findings=[
            {"effect": f.get("effect"), "parameters": f.get("parameters", {})} for f in findings
        ],
    )
    row["cut"] = (1.0 - after / before) if before and after is not None else None
    row["never_worse"] = (
        before is not None and after is not None and after <= before * (1.0 + 1e-12)
    )
    hidden = entry["effect"]
    pars = entry["parameters"]

    def is_hidden(f) -> bool:
        return (
            hidden is not None
            and f.get("effect") == hidden
            and all(p in f.get("parameters", {}) for p in pars)
        )

    row["spurious"] = [f.get("effect") + channel_suffix(f) for f in findings if not is_hidden(f)]
    if hidden is None:
        row["right"] = not findings and row["never_worse"]
        return row
    first = findings[0] if findings else None
    row["first"] = None if first is None else first.get("effect") + channel_suffix(first)
    row["named_first"] = first is not None and is_hidden(first)
    ((pname, true),) = pars.items()
    found = first.get("parameters", {}).get(pname) if row["named_first"] else None
    row["found"] = found
    row["magnitude_error"] = _magnitude_error(found, true)
    row["departure_error"] = _departure_error(found, true, entry["declared"][pname])
    row["magnitude_ok"] = (
        row["magnitude_error"] is not None and abs(row["magnitude_error"]) <= GOAL_MAGNITUDE
    )
    row["cut_ok"] = row["cut"] is not None and row["cut"] >= GOAL_CUT
    row["right"] = bool(
        row["named_first"]
        and row["magnitude_ok"]
        and row["cut_ok"]
        and not row["spurious"]
        and row["never_worse"]
    )
    return row


def channel_suffix(f: dict) -> str:
    """ ":<channel>" of a sensor finding (its parameter is sensor.<channel>.<kind>)."""
    for name in f.get("parameters", {}):
        if name.startswith("sensor."):
            return ":" + name.split(".")[1]
    return ""


def summarise(rows: list[dict]) -> dict:
    eff = [r for r in rows if r["effect"] is not None]
    clean = [r for r in rows if r["effect"] is None]
    ran = [r for r in rows if r["ok"]]

    def rate(items, key):
        return sum(bool(r.get(key)) for r in items) / len(items) if items else None

    walls = [r["wall_s"] for r in ran]
    per50 = [r["wall_s"] * 50.0 / r["duration_s"] for r in ran]
    summary = {
        "logs": len(rows),
        "effect_logs": len(eff),
        "clean_logs": len(clean),
        "failed_runs": [r["name"] for r in rows if not r["ok"]],
        "right_rate": rate(eff, "right"),
        "named_first_rate": rate(eff, "named_first"),
        "magnitude_within_25pct_rate": rate(eff, "magnitude_ok"),
        "cut_60pct_rate": rate(eff, "cut_ok"),
        "effect_logs_with_spurious": sum(bool(r.get("spurious")) for r in eff),
        "clean_logs_with_findings": sum(bool(r.get("findings")) for r in clean),
        "false_findings_on_clean": sum(len(r.get("findings", [])) for r in clean),
        "never_worse_violations": [r["name"] for r in ran if not r["never_worse"]],
        "wall_s_mean": sum(walls) / len(walls) if walls else None,
        "wall_s_max": max(walls) if walls else None,
        "wall_s_per_50s_log_max": max(per50) if per50 else None,
        "cpu_s_mean": sum(r["cpu_s"] for r in ran) / len(ran) if ran else None,
        "cpu_s_per_50s_log_max": max(r["cpu_s"] * 50.0 / r["duration_s"] for r in ran)
        if ran
        else None,
        "load_average_1min": os.getloadavg()[0],
    }
    summary["goals"] = {
        "right >= 90 % of effect logs": summary["right_rate"] is not None
        and summary["right_rate"] >= GOAL_RIGHT,
        "0 findings on clean logs": summary["false_findings_on_clean"] == 0
        and not any(not r["ok"] for r in clean),
        "error never larger after": not summary["never_worse_violations"]
        and not summary["failed_runs"],
        "<= 30 s per 50 s log": summary["wall_s_per_50s_log_max"] is not None
        and summary["wall_s_per_50s_log_max"] <= GOAL_WALL_PER_50S,
    }
    return summary


def fmt(x, spec=".3f", none="-"):
    return none if x is None else format(x, spec)


def signed_percent(x):
    return "-" if x is None else f"{100 * x:+.0f}%"


def pct(x):
    return "-" if x is None else f"{100 * x:.0f} %"


def hidden_text(r: dict) -> str:
    """The effect hidden in a judged log and its true values, or "clean"."""
    if r["effect"] is None:
        return "clean"
    return f"{r['effect']} {', '.join(f'{v:.4g}' for v in r['true'].values())}"


def first_finding(r: dict) -> str:
    """The first finding's effect (and channel) of a judged log, or "none"."""
    if not r["findings"]:
        return "none"
    return r["findings"][0]["effect"] + channel_suffix(r["findings"][0])


def print_rows(rows: list[dict]) -> None:
    """One line per judged log (:func:`judge`'s rows): what was hidden, found, cut, right."""
    head = (
        f"{'log':<27s} {'hidden':<38s} {'first finding':<34s} {'found':>10s} {'val err':>8s} "
        f"{'before':>6s} {'after':>6s} {'cut':>5s} {'spurious':<24s} {'wall':>6s} {'CPU':>6s} ok"
    )
    print(head)
    print("-" * len(head))
    for r in rows:
        hidden = hidden_text(r)
        if not r["ok"]:
            print(f"{r['name']:<27s} {hidden:<38s} FAILED: {r['error'][:90]}")
            continue
        first = first_finding(r)
        cut = "-" if r.get("cut") is None else f"{100 * r['cut']:.0f}%"
        print(
            f"{r['name']:<27s} {hidden:<38s} {first[:34]:<34s} {fmt(r.get('found'), '.4g'):>10s} "
            f"{signed_percent(r.get('magnitude_error')):>8s} "
            f"{fmt(r.get('error_before'), '.4f'):>6s} {fmt(r.get('error_after'), '.4f'):>6s} "
            f"{cut:>5s} {','.join(r.get('spurious', []))[:24]:<24s} {r['wall_s']:6.1f} "
            f"{fmt(r.get('cpu_s'), '6.1f'):>6s} {'yes' if r['right'] else 'no'}"
        )


def print_table(rows: list[dict], summary: dict, elapsed_s: float) -> None:
    print_rows(rows)
    s = summary

    print()
    print(
        f"effect logs {s['effect_logs']}, clean logs {s['clean_logs']}, failed runs "
        f"{len(s['failed_runs'])}"
    )
    print(
        "right (named first, value within +-25 % of the true value, cut >= 60 %, nothing "
        "spurious, never worse): "
        f"{pct(s['right_rate'])}  (goal >= 90 %)"
    )
    print(
        f"  named first {pct(s['named_first_rate'])}, value within +-25 % "
        f"{pct(s['magnitude_within_25pct_rate'])}, "
        f"error cut >= 60 % {pct(s['cut_60pct_rate'])}, effect logs with a spurious finding "
        f"{s['effect_logs_with_spurious']}"
    )
    print(
        f"clean logs: {s['false_findings_on_clean']} findings in {s['clean_logs_with_findings']} "
        f"of {s['clean_logs']} logs (goal 0)"
    )
    print(
        f"never-worse violations: {len(s['never_worse_violations'])} "
        f"{', '.join(s['never_worse_violations'])} (goal 0)"
    )
    print(
        f"wall time per log: mean {fmt(s['wall_s_mean'], '.1f')} s, max "
        f"{fmt(s['wall_s_max'], '.1f')} s; "
        f"per 50 s log at most {fmt(s['wall_s_per_50s_log_max'], '.1f')} s (goal <= 30 s)"
    )
    print(
        f"CPU time per log: mean {fmt(s['cpu_s_mean'], '.1f')} s, per 50 s log at most "
        f"{fmt(s['cpu_s_per_50s_log_max'], '.1f')} s (the wall time is the CPU time only on an "
        f"idle machine; load average now {s['load_average_1min']:.1f})"
    )
    print("goals: " + "; ".join(f"{k}: {'met' if v else 'NOT met'}" for k, v in s["goals"].items()))
    print(f"bench wall time {elapsed_s:.0f} s")


def print_markdown(rows: list[dict], summary: dict, elapsed_s: float) -> None:
    """The confusion table and the summary as Markdown (for docs/residual.md)."""
    print(
        "| log | hidden | first finding | found | value error | error before -> after | cut | "
        "spurious | wall [s] | CPU [s] | right |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        hidden = hidden_text(r)
        if not r["ok"]:
            print(
                f"| {r['name']} | {hidden} | failed: {r['error'][:60]} | | | | | | "
                f"{r['wall_s']:.0f} | | no |"
            )
            continue
        first = first_finding(r)
        cut = "-" if r.get("cut") is None else f"{100 * r['cut']:.0f} %"
        print(
            f"| {r['name']} | {hidden} | {first} | {fmt(r.get('found'), '.4g')} | "
            f"{signed_percent(r.get('magnitude_error'))} "
            f"| {fmt(r.get('error_before'))} -> {fmt(r.get('error_after'))} | {cut} "
            f"| {', '.join(r.get('spurious', [])) or '-'} | {r['wall_s']:.0f} | {r['cpu_s']:.0f} "
            f"| {'yes' if r['right'] else 'no'} |"
        )
    s = summary

    print()
    print(
        f"- right: {pct(s['right_rate'])} of {s['effect_logs']} effect logs (goal >= 90 %); named "
        f"first {pct(s['named_first_rate'])}, value within +-25 % of the true value "
        f"{pct(s['magnitude_within_25pct_rate'])}, error cut >= 60 % {pct(s['cut_60pct_rate'])}, "
        f"{s['effect_logs_with_spurious']} with a spurious finding"
    )
    print(
        f"- clean logs: {s['false_findings_on_clean']} findings in {s['clean_logs_with_findings']} "
        f"of {s['clean_logs']} (goal 0)"
    )
    print(
        f"- never-worse violations: {len(s['never_worse_violations'])} (goal 0); failed runs: "
        f"{len(s['failed_runs'])}"
    )
    print(
        f"- wall per log mean {fmt(s['wall_s_mean'], '.0f')} s, max "
        f"{fmt(s['wall_s_max'], '.0f')} s; CPU per "
        f"log mean {fmt(s['cpu_s_mean'], '.0f')} s, per 50 s log at most "
        f"{fmt(s['cpu_s_per_50s_log_max'], '.0f')} s "
        f"(goal <= 30 s per 50 s log)"
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description="pals residual on the residual corpus: the confusion table"
    )
    ap.add_argument(
        "--corpus", default="/tmp/pals_corpus", help="corpus directory (generated if missing)"
    )
    ap.add_argument("--quick", action="store_true", help="the 8-log 20 s subset of the corpus")
    ap.add_argument("--jobs", type=int, default=2, help="CLI runs at once (1 or 2)")
    ap.add_argument("--only", default="", help="comma-separated log names")
    ap.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, help="seconds per CLI run")
    ap.add_argument("--json", action="store_true", help="print the results document as JSON")
    ap.add_argument(
        "--results",
        metavar="FILE",
        help="print the table of a saved results document "
        "(bench_results.json) without running anything",
    )
    ap.add_argument("--markdown", action="store_true", help="the table as Markdown")
    args = ap.parse_args(argv)
    if args.results:
        doc = json.loads(Path(args.results).read_text())
        rows = [rejudge(r) for r in doc["logs"]]
        (print_markdown if args.markdown else print_table)(
            rows,
            summarise(rows)
            | {"load_average_1min": doc["summary"].get("load_average_1min", float("nan"))},
            doc.get("bench_wall_s", float("nan")),
        )
        return 0
    jobs = max(1, min(args.jobs, 2))
    t0 = time.perf_counter()
    say = (
        (lambda m: print(m, file=sys.stderr, flush=True))
        if args.json
        else (lambda m: print(m, flush=True))
    )
    only = [n for n in args.only.split(",") if n] or None
    doc = RC.generate(args.corpus, args.quick, jobs, only, progress=lambda m: say(f"generated {m}"))
    wanted = {c.name for c in RC.corpus_cases(args.quick)}
    entries = [
        e for e in doc["logs"] if e["name"] in wanted and (only is None or e["name"] in only)
    ]
    if not entries:
        print("error: no log of the corpus selected", file=sys.stderr)
        return 2

    out = Path(args.corpus) / ("bench_results_quick.json" if args.quick else "bench_results.json")
    partial = out.with_suffix(".partial.json")
    finished: list[dict] = []
    lock = threading.Lock()

    def one(entry):
        row = judge(entry, run_cli(entry["path"], args.timeout))
        say(f"{entry['name']}: {'right' if row['right'] else 'not right'} ({row['wall_s']:.0f} s)")
        with lock:  # rows so far, for a run stopped before the end
            finished.append(row)
            partial.write_text(
                json.dumps({"summary": summarise(finished), "logs": finished}, indent=1)
            )
        return row

    with ThreadPoolExecutor(max_workers=jobs) as pool:
        rows = list(pool.map(one, entries))
    summary = summarise(rows)
    elapsed = time.perf_counter() - t0
    result = {"summary": summary, "logs": rows, "bench_wall_s": elapsed, "corpus": str(args.corpus)}
    if only is None:
        out.write_text(json.dumps(result, indent=1))
    partial.unlink(missing_ok=True)
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        print()
        (print_markdown if args.markdown else print_table)(rows, summary, elapsed)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
