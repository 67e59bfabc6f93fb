"""Coverage-guided fuzz targets (atheris, libFuzzer) for every pals log reader.

    pip install 'pals-rig[fuzz]'                     # atheris
    python bench/fuzz/targets.py log -runs=20000     # corpus: bench/fuzz/corpus/log (seeded)
    python bench/fuzz/targets.py mcap -max_total_time=600 -rss_limit_mb=2048 -timeout=5

FORMAT is one of mcap, log, asc, blf, trc, dbc (see tests/fuzz/fuzzlib.py). The corpus
directory is seeded with the real files fuzzlib makes with the project's own writers. An input
whose outcome is a *crash* (an exception other than a one-line LogFormatError, or garbage let
through) raises, so libFuzzer stops and saves it as ``crash-*``; ``-timeout`` catches hangs and
``-rss_limit_mb`` runaway memory. Replay a saved input: ``python bench/fuzz/targets.py FORMAT
crash-...`` (libFuzzer runs the given files once).
"""

from __future__ import annotations

import logging
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1] / "tests" / "fuzz"))


class FuzzFinding(Exception):
    """A crash or garbage outcome (the message says which)."""


def main() -> None:
    import atheris

    if len(sys.argv) < 2 or sys.argv[1].startswith("-"):
        sys.exit("usage: targets.py FORMAT [libFuzzer options] [corpus or input files]")
    fmt = sys.argv.pop(1)
    logging.disable(logging.CRITICAL)
    with atheris.instrument_imports(include=["can_bridge", "analysis"]):
        import fuzzlib as fl

        from analysis import log_tables, report  # noqa: F401 - instrumented
        from can_bridge import decode, logfiles  # noqa: F401
    if fmt not in fl.FORMATS:
        sys.exit(f"unknown format {fmt!r}: {', '.join(fl.FORMATS)}")
    files = [a for a in sys.argv[1:] if not a.startswith("-")]
    if not files:  # no corpus given: the seeded one
        corpus = HERE / "corpus" / fmt
        corpus.mkdir(parents=True, exist_ok=True)
        if not any(corpus.iterdir()):
            for i, data in enumerate(fl.seeds(fmt)):
                (corpus / f"seed{i}").write_bytes(data)
        sys.argv.append(str(corpus))
    tmp = Path(tempfile.mkdtemp(prefix=f"pals-atheris-{fmt}-"))

    def one_input(data: bytes) -> None:
        out = fl.classify_bytes(fmt, data, tmp)
        if out.kind == "crash":
            raise FuzzFinding(out.detail)

    atheris.Setup(sys.argv, one_input)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
