"""The result store of a sweep: one Parquet row per finished case, keyed by the case key.

Layout of a sweep directory::

    DIR/sweep.json                       manifest: the sweep's definition, case count, version
    DIR/parts/<case_key>.<status>.parquet  one row per finished case (status "ok" or "error")
    DIR/results.parquet                  all rows, consolidated at the end of a run
    DIR/results.csv                      the same, with --csv

Every file is written under a temporary name and renamed into place (atomic), so a part file
exists only if its row is complete; the finished cases are known from the file names and the
``case_key``/``status`` columns of ``results.parquet``. Readers de-duplicate by key, keeping
the newest ``finished_at`` (a retried case that now succeeds replaces its error row).
Crash safety in detail: docs/sweep.md.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import time
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from analysis.errors import ConfigError, LogFormatError

log = logging.getLogger(__name__)

MANIFEST = "sweep.json"
PARTS = "parts"
RESULTS = "results.parquet"
RESULTS_CSV = "results.csv"
FORMAT = "pals-sweep/1"
STATUSES = ("ok", "error")

#: Bookkeeping columns of every row (besides the case's own columns and the metrics).
BOOKKEEPING = ("status", "error", "runtime_s", "worker", "finished_at")


def _atomic_write(path: Path, write) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{time.monotonic_ns()}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


class ResultStore:
    """Rows of one sweep directory. Not thread-safe: the sweep client is its only writer."""

    def __init__(self, directory: str | os.PathLike):
        self.dir = Path(directory)
        self.parts = self.dir / PARTS

    # -- manifest ---------------------------------------------------------------------------
    def manifest(self) -> dict[str, Any] | None:
        path = self.dir / MANIFEST
        if not path.exists():
            return None
        try:
            doc = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise LogFormatError(f"{path}: not a sweep manifest ({exc})") from None
        if doc.get("format") != FORMAT:
            raise LogFormatError(
                f"{path}: not a pals sweep manifest (format {doc.get('format')!r})"
            )
        return doc

    def create_or_check(
        self, description: dict[str, Any], n_cases: int, version: str = ""
    ) -> dict[str, Any]:
        """Write the manifest of a new sweep, or check that ``DIR`` holds this same sweep.

        A directory holding a *different* sweep is refused: its rows would mix into this
        sweep's table and its figures.
        """
        old = self.manifest()
        if old is not None:
            if _canon(old.get("spec")) != _canon(description):
                diff = _diff(old.get("spec") or {}, description)
                raise ConfigError(
                    f"{self.dir} holds a different sweep ({diff}); "
                    "use another --out, or the same options to resume it"
                )
            return old
        self.dir.mkdir(parents=True, exist_ok=True)
        self.parts.mkdir(exist_ok=True)
        doc = {
            "format": FORMAT,
            "spec": description,
            "cases": int(n_cases),
            "pals_version": version,
            "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        _atomic_write(self.dir / MANIFEST, lambda p: p.write_text(json.dumps(doc, indent=2) + "\n"))
        return doc

    @contextlib.contextmanager
    def lock(self):
        """Exclusive use of the directory by one sweep process (``DIR/.lock``, flock)."""
        import fcntl

        self.dir.mkdir(parents=True, exist_ok=True)
        with open(self.dir / ".lock", "a+") as f:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                f.seek(0)
                holder = f.read().strip() or "?"
                raise ConfigError(
                    f"{self.dir} is in use by another pals sweep (pid {holder})"
                ) from None
            f.seek(0)
            f.truncate()
            f.write(str(os.getpid()))
            f.flush()
            try:
                yield self
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)

    # -- rows -------------------------------------------------------------------------------
    def finished(self) -> dict[str, str]:
        """``{case_key: status}`` of every recorded case (newest record wins)."""
        out: dict[str, str] = {}
        results = self.dir / RESULTS
        if results.exists():
            t = pq.read_table(results, columns=["case_key", "status"]).to_pydict()
            out.update(zip(t["case_key"], t["status"]))  # consolidated: one row per key
        parts: dict[str, str] = {}
        for key, status, _ in self._part_files():
            # parts are newer than the consolidated rows; "ok" beats an error part of the same
            # key (write() removes the error part right after the ok one lands)
            if parts.get(key) != "ok":
                parts[key] = status
        out.update(parts)
        return out

    def _part_files(self) -> list[tuple[str, str, Path]]:
        if not self.parts.is_dir():
            return []
        found = []
        for entry in os.scandir(self.parts):
            name = entry.name
            if name.startswith(".") or not name.endswith(".parquet"):
                continue
            stem = name[: -len(".parquet")]
            key, _, status = stem.partition(".")
            if status in STATUSES:
                found.append((key, status, Path(entry.path)))
        return found

    def write(self, row: dict[str, Any]) -> Path:
        """Record one finished case (a flat dict with ``case_key`` and ``status``)."""
        key, status = row["case_key"], row["status"]
        if status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, got {status!r}")
        self.parts.mkdir(parents=True, exist_ok=True)
        path = self.parts / f"{key}.{status}.parquet"
        table = pa.Table.from_pylist([row])
        _atomic_write(path, lambda p: pq.write_table(table, p))
        other = self.parts / f"{key}.{'error' if status == 'ok' else 'ok'}.parquet"
        if status == "ok" and other.exists():  # a retried case that now succeeds
            other.unlink()
        return path

    def table(self) -> pa.Table | None:
        """All rows (consolidated + parts), one per case key, newest ``finished_at`` wins."""
        tables = []
        results = self.dir / RESULTS
        if results.exists():
            tables.append(pq.read_table(results))
        for _, _, path in sorted(self._part_files()):
            try:
                tables.append(pq.read_table(path))
            # only a foreign file can be bad: parts are atomic
            except (OSError, pa.ArrowInvalid) as exc:
                log.warning("skipping unreadable part %s: %s", path, exc)
        if not tables:
            return None
        try:
            table = pa.concat_tables(tables, promote_options="permissive")
        except (pa.ArrowInvalid, pa.ArrowTypeError):
            # a column with different types in different rows (a runner that returned a number
            # in one case and text in another): keep every row, as text where they disagree
            import pandas as pd

            df = pd.concat([t.to_pandas() for t in tables], ignore_index=True)
            for c in df.columns:
                kinds = {type(v) for v in df[c] if v is not None and v == v}
                if len(kinds) > 1:
                    df[c] = df[c].map(lambda v: None if v is None or v != v else str(v))
            table = pa.Table.from_pandas(df, preserve_index=False)
        return _dedupe(table)

    def dataframe(self):
        """All rows as a pandas DataFrame (empty if none), sorted by scheme, road, case key."""
        import pandas as pd

        table = self.table()
        if table is None:
            return pd.DataFrame(columns=["case_key", *BOOKKEEPING])
        df = table.to_pandas()
        sort = [c for c in ("scheme", "road", "sample", "case_key") if c in df.columns]
        return df.sort_values(sort, kind="stable").reset_index(drop=True)

    def consolidate(self, csv: bool = False) -> Path | None:
        """Merge parts into ``results.parquet`` (and ``results.csv``); delete merged parts."""
        merged = self._part_files()
        table = self.table()
        if table is None:
            return None
        df = self.dataframe()
        table = pa.Table.from_pandas(df, preserve_index=False)
        out = self.dir / RESULTS
        _atomic_write(out, lambda p: pq.write_table(table, p))
        if csv:
            _atomic_write(self.dir / RESULTS_CSV, lambda p: df.to_csv(p, index=False))
        for _, _, path in merged:
            try:
                path.unlink()
            except FileNotFoundError:
                pass
        return out


def _dedupe(table: pa.Table) -> pa.Table:
    keys = table.column("case_key").to_pylist()
    stamps = (
        table.column("finished_at").to_pylist()
        if "finished_at" in table.column_names
        else [""] * len(keys)
    )
    best: dict[str, int] = {}
    for i, (k, f) in enumerate(zip(keys, stamps)):
        # later rows (parts, read after results.parquet) win ties
        if k not in best or (f or "") >= (stamps[best[k]] or ""):
            best[k] = i
    if len(best) == len(keys):
        return table
    return table.take(sorted(best.values()))


def _canon(doc: Any) -> str:
    return json.dumps(doc, sort_keys=True)


def _diff(old: dict, new: dict) -> str:
    names = sorted(k for k in set(old) | set(new) if _canon(old.get(k)) != _canon(new.get(k)))
    return "differs in " + ", ".join(names) if names else "differs"
