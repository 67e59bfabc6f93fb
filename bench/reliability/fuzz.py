"""Part ``fuzz``: ``bench/fuzz/run.py`` on every reader (MCAP, candump, ASC, BLF, TRC, DBC).

Mutants: truncation at boundaries and at random, bit flips, wrong and huge lengths,
duplicated and reordered records, time going backwards, garbage lines; for the file readers
also an empty file, a directory and a FIFO. Target: no crash, no hang.
"""

from __future__ import annotations

import json
import subprocess
import tempfile
from pathlib import Path

from reliability.common import PY, REPO, row


def part_fuzz(args) -> None:
    print(f"fuzz: {args.fuzz_inputs} mutants per format", flush=True)
    out = Path(tempfile.mkdtemp(prefix="pals-rel-fuzz-")) / "fuzz.json"
    cmd = [
        PY,
        str(REPO / "bench" / "fuzz" / "run.py"),
        "--inputs",
        str(args.fuzz_inputs),
        "--json",
        str(out),
    ]
    subprocess.run(cmd, cwd=REPO)
    for r in json.loads(out.read_text()):
        c = r["counts"]
        row(
            "fuzz",
            f"fuzz {r['format']}",
            f"{r['inputs']} inputs: mutants (truncation at boundaries/random, bit flips, "
            f"wrong/huge lengths, duplicate/reorder, time backwards, garbage lines)"
            + (
                " of frames fed to the decoder"
                if r["format"] == "dbc"
                else " + an empty file, a directory, a FIFO"
            ),
            f"clean {c['clean']}, partial {c['partial']}, rejected {c['rejected']}, "
            f"crash {c['crash']}, hang {c['hang']}; p50 {r['per_input_ms']['p50']} ms/input",
            "crash 0, hang 0 (limits 5 s, 1 GB per input)",
            c["crash"] == 0 and c["hang"] == 0,
        )
