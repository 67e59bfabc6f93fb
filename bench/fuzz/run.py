"""Mutation fuzzing of every pals log reader, in bounded time and memory; prints outcome counts.

    python bench/fuzz/run.py                       # 10 000 mutants per format (slow on 2 cores)
    python bench/fuzz/run.py --inputs 500 --formats log mcap --json out.json
    python bench/fuzz/run.py --repro mcap 1234     # write mutant 1234 of mcap to ./repro.mcap

Per format: the seeds of ``tests/fuzz/fuzzlib.py``, mutant ``i`` built deterministically from
(format, --seed, i) (truncations, bit flips, wrong lengths, duplicated / reordered records,
time going backwards, huge lengths, garbage lines, two at once), plus an empty file, a
directory and a FIFO. Each input runs in a worker under ``--timeout-s`` (a *hang*: the worker
is killed by its pid) and ``--memory-mb`` of address space (``RLIMIT_AS``; a MemoryError or a
killed worker is a *crash*). Outcomes (fuzzlib): clean / partial / rejected / crash / hang;
the target is crash = hang = 0.
"""

from __future__ import annotations

import argparse
import json
import resource
import select
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests" / "fuzz"))

SPECIAL = {-1: "empty", -2: "directory", -3: "fifo"}


# ------------------------------------------------------------------------------------- worker


def _vm_size_bytes() -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    return 0


def worker(fmt: str, base_seed: int, memory_mb: int) -> None:
    import logging

    logging.disable(logging.CRITICAL)  # readers log each problem; the outcome is what counts
    import fuzzlib as fl

    seed_files = fl.seeds(fmt)
    tmp = Path(tempfile.mkdtemp(prefix=f"pals-fuzz-{fmt}-"))
    specials = fl.special_paths(tmp, fmt) if fmt != "dbc" else {}
    for s in seed_files:  # warm up every import before the limit is set
        fl.classify_bytes(fmt, s, tmp)
    if memory_mb > 0:
        limit = _vm_size_bytes() + memory_mb * 1024 * 1024
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    out = sys.stdout
    out.write("ready\n")
    out.flush()
    for line in sys.stdin:
        i = int(line)
        if i < 0:
            name = SPECIAL[i]
            if name not in specials:
                res = {"i": i, "kind": name, "outcome": "rejected", "detail": "n/a for dbc"}
            else:
                o = fl.classify(fmt, specials[name])
                res = {"i": i, "kind": name, "outcome": o.kind, "detail": o.detail}
        else:
            kind, data = fl.mutant(fmt, seed_files, i, base_seed)
            o = fl.classify_bytes(fmt, data, tmp)
            res = {"i": i, "kind": kind, "outcome": o.kind, "detail": o.detail}
        out.write(json.dumps(res) + "\n")
        out.flush()


# ------------------------------------------------------------------------------------- parent


class Worker:
    def __init__(self, fmt: str, base_seed: int, memory_mb: int, start_timeout_s: float = 120.0):
        self.proc = subprocess.Popen(
            [sys.executable, __file__, "--worker", fmt, str(base_seed), str(memory_mb)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            cwd=REPO,
            text=True,
            bufsize=1,
        )
        line = self._readline(start_timeout_s)
        if line != "ready":
            err = self.kill()
            raise RuntimeError(f"fuzz worker for {fmt} did not start: {line!r} {err[-2000:]}")

    def _readline(self, timeout_s: float) -> str | None:
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout_s)
        if not ready:
            return None
        line = self.proc.stdout.readline()
        return line.strip() if line else ""

    def run(self, i: int, timeout_s: float) -> dict | None:
        """Result of input ``i``; None on timeout; {} when the worker died."""
        try:
            self.proc.stdin.write(f"{i}\n")
            self.proc.stdin.flush()
        except BrokenPipeError:
            return {}
        line = self._readline(timeout_s)
        if line is None:
            return None
        if not line:
            return {}
        return json.loads(line)

    def kill(self) -> str:
        if self.proc.poll() is None:
            self.proc.kill()  # our own worker, by its pid
        try:
            _, err = self.proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            err = ""
        return err or ""


def fuzz_format(
    fmt: str,
    n_inputs: int,
    *,
    base_seed: int = 0,
    timeout_s: float = 5.0,
    memory_mb: int = 1024,
    budget_s: float | None = None,
    progress=None,
) -> dict:
    """Run the special inputs and mutants 0..n_inputs-1 of ``fmt``; -> counts and examples."""
    counts: Counter = Counter()
    by_kind: dict[str, Counter] = {}
    examples: list[dict] = []
    times: list[float] = []
    w = Worker(fmt, base_seed, memory_mb)
    t_start = time.monotonic()
    done = 0
    # the decoder target reads no file: no empty file, directory or FIFO for it
    indices = ([] if fmt == "dbc" else list(SPECIAL)) + list(range(n_inputs))
    try:
        for i in indices:
            if budget_s is not None and time.monotonic() - t_start > budget_s:
                break
            t0 = time.monotonic()
            res = w.run(i, timeout_s)
            times.append(time.monotonic() - t0)
            if res is None:
                w.kill()
                res = {
                    "i": i,
                    "kind": SPECIAL.get(i, "?"),
                    "outcome": "hang",
                    "detail": f"no result within {timeout_s:g} s",
                }
                w = Worker(fmt, base_seed, memory_mb)
            elif res == {}:
                err = w.kill()
                tail = err.strip().splitlines()[-1:] if err.strip() else ["(no stderr)"]
                res = {
                    "i": i,
                    "kind": SPECIAL.get(i, "?"),
                    "outcome": "crash",
                    "detail": f"worker died (exit {w.proc.returncode}): {tail[0][:200]}",
                }
                w = Worker(fmt, base_seed, memory_mb)
            counts[res["outcome"]] += 1
            by_kind.setdefault(res["kind"], Counter())[res["outcome"]] += 1
            if res["outcome"] in ("crash", "hang") and len(examples) < 20:
                examples.append(res)
            done += 1
            if progress and done % 500 == 0:
                progress(f"  {fmt}: {done}/{len(indices)} {dict(counts)}")
    finally:
        w.kill()
    times.sort()
    return {
        "format": fmt,
        "inputs": done,
        "requested": len(indices),
        "counts": {k: counts.get(k, 0) for k in ("clean", "partial", "rejected", "crash", "hang")},
        "by_mutation": {k: dict(v) for k, v in sorted(by_kind.items())},
        "examples": examples,
        "wall_s": round(time.monotonic() - t_start, 2),
        "per_input_ms": {
            "p50": round(1e3 * times[len(times) // 2], 2) if times else None,
            "max": round(1e3 * times[-1], 2) if times else None,
        },
        "limits": {"timeout_s": timeout_s, "memory_mb": memory_mb},
    }


def main(argv=None) -> int:
    import fuzzlib as fl

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--inputs", type=int, default=10_000, help="mutants per format")
    ap.add_argument("--formats", nargs="+", default=list(fl.FORMATS), choices=fl.FORMATS)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout-s", type=float, default=5.0, help="per input (wall clock)")
    ap.add_argument(
        "--memory-mb", type=int, default=1024, help="address space per worker above its baseline"
    )
    ap.add_argument("--budget-s", type=float, default=None, help="wall-clock budget per format")
    ap.add_argument("--json", dest="json_path", default=None, help="also write the results as JSON")
    ap.add_argument(
        "--repro",
        nargs=2,
        metavar=("FORMAT", "INDEX"),
        help="write mutant INDEX of FORMAT to ./repro.<fmt> and classify it",
    )
    ap.add_argument("--worker", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        worker(args.worker[0], int(args.worker[1]), int(args.worker[2]))
        return 0
    if args.repro:
        fmt, i = args.repro[0], int(args.repro[1])
        kind, data = fl.mutant(fmt, fl.seeds(fmt), i, args.seed)
        path = Path(f"repro.{fmt if fmt != 'dbc' else 'bin'}")
        path.write_bytes(data)
        print(f"{path}: mutant {i} ({kind}), {len(data)} bytes: {fl.classify(fmt, path)}")
        return 0
    results = []
    print(
        f"fuzz: {args.inputs} mutants per format + empty/directory/FIFO; limits "
        f"{args.timeout_s:g} s and {args.memory_mb} MB per input"
    )
    print(
        f"{'format':8s} {'inputs':>7s} {'clean':>7s} {'partial':>8s} {'rejected':>9s} "
        f"{'crash':>6s} {'hang':>5s} {'p50 ms':>7s} {'max ms':>8s} {'wall s':>7s}",
        flush=True,
    )
    for fmt in args.formats:
        r = fuzz_format(
            fmt,
            args.inputs,
            base_seed=args.seed,
            timeout_s=args.timeout_s,
            memory_mb=args.memory_mb,
            budget_s=args.budget_s,
            progress=lambda s: print(s, file=sys.stderr, flush=True),
        )
        results.append(r)
        c = r["counts"]
        print(
            f"{fmt:8s} {r['inputs']:7d} {c['clean']:7d} {c['partial']:8d} {c['rejected']:9d} "
            f"{c['crash']:6d} {c['hang']:5d} {r['per_input_ms']['p50']:7.1f} "
            f"{r['per_input_ms']['max']:8.1f} {r['wall_s']:7.1f}",
            flush=True,
        )
        for ex in r["examples"][:5]:
            print(f"    {ex['outcome']}: mutant {ex['i']} ({ex['kind']}): {ex['detail']}")
    if args.json_path:
        Path(args.json_path).write_text(json.dumps(results, indent=2) + "\n")
    bad = sum(r["counts"]["crash"] + r["counts"]["hang"] for r in results)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
