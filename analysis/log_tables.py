"""Logs as tidy DataFrames: one per schema topic, ``time_s`` from the log's first sample.

The readers (``can_bridge.logfiles``) hand over numpy columns: an MCAP file's channels
(:func:`tables_of_mcap`), or a CAN log's decoded messages (:func:`tables_of_can`), whose
signals are mapped to their schema topics and aligned onto common sample instants
(:func:`can_messages_to_topics`: per topic the base message with the most measured signals,
periodic partners matched to the nearest base instant, slower messages held).
:func:`finish_loaded` applies the parameters (an MCAP ``parameters`` record, then overrides),
adds the derived signals (``T_em = K_e * i_q``, PMSM power) and checks that rig signals are
there. docs/mcap.md and tests/files/can-schema.md give the rules in full.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping

import numpy as np
import pandas as pd

from analysis import schema
from analysis.errors import ConfigError, LogFormatError
from analysis.parameters import Parameters
from analysis.schema import TIME

log = logging.getLogger(__name__)

#: Signals of which a log must have at least one to be a rig log (the measured ones + tyre force).
RIG_SIGNALS = (*schema.CAN_MEASURED, "tyre_force_N")

#: Signals ``pals report``'s metrics read (:func:`analysis.metrics.compute_metrics`), to
#: pass as ``load_log(signals=...)``; the derived torque and power come from them.
REPORT_SIGNALS = (
    "sprung_acceleration_m_s2",
    "suspension_deflection_m",
    "iq_A",
    "hss_speed_rad_s",
    "electromagnetic_torque_Nm",
    "pmsm_power_W",
    "tyre_force_N",
)

#: Parameters the derived signals use; an override of either recomputes pmsm_power_W.
POWER_PARAMETERS = ("stator_resistance_ohm", "torque_constant_Nm_per_A")


@dataclass
class LoadedLog:
    """One log as tidy tables.

    ``topics``: topic name -> DataFrame (``time_s`` [s from the log's first sample] + signal
    columns in SI units, names from :mod:`analysis.schema`). ``frames``: CAN frame counts
    (``decoded``, ``unknown_id``, ``bad_length``, ...) for CAN logs, else None.
    ``start_time_s``: the first sample's time as recorded (epoch seconds for a rig log).
    """

    path: str
    source: str  # "mcap" | "can"
    topics: dict[str, pd.DataFrame]
    frames: dict[str, int] | None
    warnings: list[str] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    start_time_s: float = 0.0
    parameters: Parameters = field(default_factory=Parameters)
    #: end of the log [s from its first sample] when only some signals were loaded (the end
    #: every signal would give: :func:`topic_ends`); None: the end of ``topics``
    end_s: float | None = None

    def has_signal(self, name: str) -> bool:
        """Whether the log has the schema signal ``name`` (in its topic's table)."""
        df = self.topics.get(schema.topic_of(name)) if name in schema.SIGNALS else None
        return df is not None and name in df.columns

    def signal(self, name: str) -> pd.DataFrame | None:
        """``time_s`` and one signal's column from its schema topic, or None if not logged."""
        df = self.topics.get(schema.topic_of(name)) if name in schema.SIGNALS else None
        if df is None or name not in df.columns:
            return None
        return df[[TIME, name]]


@dataclass
class LoadFailure:
    """A log that could not be loaded: its path and the one line saying why."""

    path: str
    message: str


def finish_loaded(loaded: LoadedLog, overrides: Mapping[str, float] | None = None) -> LoadedLog:
    """Parameters, derived signals and the rig check of a freshly read log (in place).

    ``overrides``: parameter name -> value (SI), applied over the log's recorded parameters
    (ConfigError when one is unknown or out of range). Raises LogFormatError when the log has
    no rig samples or none of :data:`RIG_SIGNALS`.
    """
    path = loaded.path
    overrides = dict(overrides or {})
    params = Parameters()
    meta_params = _parameters_from_metadata(loaded.metadata)
    if meta_params:
        try:
            params = params.with_overrides(meta_params)
        except ValueError as exc:  # recorded outside today's ranges: the log's data still reports
            loaded.warnings.append(f"{path}: its recorded parameters are not used ({exc})")
    if overrides:
        try:
            params = params.with_overrides(overrides)
        except (KeyError, ValueError) as exc:
            raise ConfigError(f"--set: {exc.args[0] if exc.args else exc}") from None
    loaded.parameters = params
    add_derived_signals(
        loaded.topics, params, recompute_power=any(k in overrides for k in POWER_PARAMETERS)
    )
    if not any(len(df) for df in loaded.topics.values()):
        raise LogFormatError(f"{path}: no rig samples in the log")
    rig = [s for s in RIG_SIGNALS if loaded.has_signal(s)]
    if not rig:
        raise LogFormatError(
            f"{path}: no rig signals (none of {', '.join(RIG_SIGNALS)}) in "
            f"its channels {', '.join(sorted(loaded.topics))}"
        )
    return loaded


@dataclass
class McapTables:
    """An MCAP file's contents as DataFrames (the fields of ``can_bridge.logfiles.McapLog``).

    ``topics``: topic -> DataFrame (``time_s`` [s, as recorded] + one column per signal);
    ``raw_can``: DataFrame of the ``/can/raw`` frames, or None.
    """

    topics: dict[str, pd.DataFrame]
    metadata: dict[str, dict[str, str]]
    raw_can: pd.DataFrame | None
    warnings: list[str] = field(default_factory=list)
    profile: str = ""
    message_count: int = 0
    complete: bool = True
    raw_can_count: int = 0
    raw_can_start_time_s: float | None = None


def mcap_tables(mlog: Any) -> McapTables:
    """DataFrames of what ``can_bridge.logfiles.read_mcap`` read (columns are not copied)."""
    return McapTables(
        topics={name: pd.DataFrame(cols, copy=False) for name, cols in mlog.topics.items()},
        metadata=mlog.metadata,
        raw_can=None if mlog.raw_can is None else pd.DataFrame(mlog.raw_can),
        warnings=mlog.warnings,
        profile=mlog.profile,
        message_count=mlog.message_count,
        complete=mlog.complete,
        raw_can_count=mlog.raw_can_count,
        raw_can_start_time_s=mlog.raw_can_start_time_s,
    )


def _parameters_from_metadata(metadata: dict[str, dict[str, str]]) -> dict[str, float]:
    """Parameter values a simulate log recorded, as floats.

    ``pals simulate`` writes them as JSON under key ``parameters`` of its ``pals`` record; a
    record named ``parameters`` with one key per parameter is read as well. Unknown names and
    non-numbers are ignored (a log from a newer model must still load).
    """
    names = set(Parameters.__dataclass_fields__)
    found: dict[str, object] = {}
    for rec_name, rec in metadata.items():
        if rec_name == "parameters":
            found.update(rec)
        elif "parameters" in rec:
            try:
                values = json.loads(rec["parameters"])
            except ValueError:
                continue
            if isinstance(values, dict):
                found.update(values)
    out: dict[str, float] = {}
    for k, v in found.items():
        if k in names:
            try:
                x = float(v)  # type: ignore[arg-type]
            except (TypeError, ValueError):
                continue
            if np.isfinite(x):
                out[k] = x
    return out


def tables_of_mcap(path: str, mlog: Any) -> LoadedLog:
    """An MCAP file's channels as a :class:`LoadedLog` (times from its first sample).

    ``mlog``: what ``can_bridge.logfiles.read_mcap`` gives (columns per topic, metadata,
    warnings, the raw CAN frames counted only). Raises LogFormatError without signal channels.
    """
    channels = {name: cols for name, cols in mlog.topics.items() if len(cols.get(TIME, ()))}
    starts = [float(cols[TIME][0]) for cols in channels.values()]
    if mlog.raw_can_start_time_s is not None:
        starts.append(mlog.raw_can_start_time_s)
    t0 = min(starts) if starts else 0.0
    topics = {}
    for name, cols in channels.items():
        t = np.asarray(cols[TIME], dtype=float)
        # x - 0.0 is x: a simulate log's times (from 0) are not copied
        topics[name] = pd.DataFrame({**cols, TIME: t - t0 if t0 != 0.0 else t}, copy=False)
    if not topics:
        if mlog.raw_can_count:
            raise LogFormatError(
                f"{path}: MCAP has raw CAN frames only; decode them with `pals convert` first"
            )
        raise LogFormatError(
            f"{path}: MCAP has no signal channels"
            + (f" ({mlog.warnings[-1]})" if mlog.warnings else "")
        )
    warnings = list(mlog.warnings)
    warnings += rehome_signals(path, topics)
    return LoadedLog(
        path=path,
        source="mcap",
        topics=topics,
        frames=None,
        warnings=warnings,
        metadata=mlog.metadata,
        start_time_s=t0,
    )


def rehome_signals(path: str, topics: dict[str, pd.DataFrame]) -> list[str]:
    """Schema signals another tool logged on a channel other than their schema topic, moved to
    that topic (in place) when the file lacks it: the signals of each missing schema topic from
    the one channel that carries most of them, on that channel's samples. Returns one warning
    line per topic so made; a schema topic the file has is left as it is."""
    out = []
    for topic in schema.TOPICS:
        if topic.name in topics:
            continue
        best, best_cols = None, []
        for name, df in topics.items():
            cols = [s for s in topic.signal_names if s in df.columns]
            if len(cols) > len(best_cols):
                best, best_cols = name, cols
        if best is None:
            continue
        df = topics[best]
        topics[topic.name] = df[[TIME, *best_cols]]
        out.append(
            f"{path}: {', '.join(best_cols)} read from channel {best} "
            f"(pals logs {'it' if len(best_cols) == 1 else 'them'} on {topic.name})"
        )
    return out


def tables_of_can(path: str, decoded: Any, wanted: set[str] | None = None) -> LoadedLog:
    """A decoded CAN log as a :class:`LoadedLog` (its arrays are taken over, not copied).

    ``decoded``: what ``can_bridge.logfiles.read_can_log`` gives (messages, counts, problems,
    start time, spans); ``wanted``: the signals it decoded (:func:`with_measured`), None: all.
    Raises LogFormatError when no measured rig signal is in it.
    """
    counts = {k: int(v) for k, v in dict(decoded.counts).items()}
    frames = {
        "decoded": counts.get("decoded", 0),
        "unknown_id": counts.get("unknown_id", 0),
        "bad_length": counts.get("bad_length", 0),
    }
    frames.update({k: v for k, v in counts.items() if k not in frames})
    warnings = [
        str(p) if str(p).startswith(path) else f"{path}: {p}"
        for p in getattr(decoded, "problems", [])
    ]
    t0 = getattr(decoded, "start_time_s", None)
    if t0 is None:  # before the times become relative in place
        t0 = _first_time(decoded.messages)
    if getattr(decoded, "raw", None) is not None:
        decoded.raw = None  # the frames themselves are not needed any more: free them early
    # the decoded arrays are ours: their times become relative in place (no copy per message)
    topics = can_messages_to_topics(decoded.messages, start_time_s=t0, in_place=True)
    measured = [
        s
        for s in schema.CAN_MEASURED
        if s in topics.get(schema.topic_of(s), pd.DataFrame()).columns
    ]
    spans = getattr(decoded, "spans", None)
    if not measured and wanted is not None and spans:
        # measured signals of topics not loaded count as well (as when every signal is loaded)
        measured = [
            s for n, _t, sigs in spans.values() if n for s in sigs if s in schema.CAN_MEASURED
        ]
    if not measured:
        total = counts.get("total", sum(counts.values()))
        raise LogFormatError(
            f"{path}: no rig frames (no drive TPDO or rig I/O TPDO1 among {total} frames; "
            f"{frames['unknown_id']} with unknown identifiers, {frames['bad_length']} of wrong "
            f"length)"
        )
    if t0 is None:
        t0 = _first_time(decoded.messages)
    end_s = None
    if wanted is not None and spans:
        end_s = max(topic_ends(spans, float(t0)).values(), default=None)
    return LoadedLog(
        path=path,
        source="can",
        topics=topics,
        frames=frames,
        warnings=warnings,
        start_time_s=float(t0),
        end_s=end_s,
    )


def with_measured(signals: Iterable[str]) -> set[str]:
    """``signals`` and the measured signals (``schema.CAN_MEASURED``) of their topics: those
    decide the base message of each topic (:func:`can_messages_to_topics`). Measured signals of
    other topics (shaft angle, road position for the metrics) are not decoded: ~30 MB of columns
    each on a 1-hour log."""
    wanted = set(signals)
    topics = {schema.topic_of(s) for s in wanted if s in schema.SIGNALS}
    return wanted | {s for s in schema.CAN_MEASURED if schema.topic_of(s) in topics}


def topic_ends(
    spans: Mapping[str, tuple[int, float, tuple[str, ...]]], start_time_s: float
) -> dict[str, float]:
    """Last sample time [s from ``start_time_s``] of each topic :func:`can_messages_to_topics`
    builds from messages with ``spans`` (name -> (samples, latest time [s], signal names)),
    by the same rules: a signal's owner is the message with the most samples, a topic's base
    message the one with the most measured signals, then samples, then signals, then name.
    Lets a log read with only some signals report the end all signals would give."""
    owner: dict[str, tuple[str, int]] = {}
    for name, (n, _t, sigs) in spans.items():
        if n == 0:
            continue
        for sig in sigs:
            if sig in schema.SIGNALS and (sig not in owner or owner[sig][1] < n):
                owner[sig] = (name, n)
    by_topic: dict[str, list[tuple[str, int, float, list[str]]]] = {}
    for name, (n, t_max, sigs) in spans.items():
        if n == 0:
            continue
        per_topic: dict[str, list[str]] = {}
        for sig in sigs:
            if owner.get(sig, ("",))[0] == name:
                per_topic.setdefault(schema.topic_of(sig), []).append(sig)
        for topic, cols in per_topic.items():
            by_topic.setdefault(topic, []).append((name, n, t_max, cols))
    measured = set(schema.CAN_MEASURED)
    ends = {}
    for topic, parts in by_topic.items():
        parts.sort(key=lambda p: (-sum(s in measured for s in p[3]), -p[1], -len(p[3]), p[0]))
        ends[topic] = parts[0][2] - start_time_s  # as rel[-1] = t_sorted[-1] - t0
    return ends


def _first_time(messages: Mapping[str, Mapping[str, np.ndarray]]) -> float:
    firsts = [float(np.min(m[TIME])) for m in messages.values() if len(m.get(TIME, ())) > 0]
    return min(firsts) if firsts else 0.0


def can_messages_to_topics(
    messages: Mapping[str, Mapping[str, np.ndarray]],
    start_time_s: float | None = None,
    *,
    in_place: bool = False,
) -> dict[str, pd.DataFrame]:
    """Decoded CAN messages -> per-topic DataFrames aligned as the module docstring describes.

    ``messages``: message name -> {"time_s": times [s], signal name: values}. Signals outside
    the schema are skipped (logged at debug level); a signal two messages carry (e.g. the
    heartbeat state of two nodes) is taken from the message with more samples.
    ``in_place``: the caller gives the arrays away: float64 ``time_s`` arrays become the
    relative times in place (no copy of a 1-hour log's timestamps).
    """
    t0 = _first_time(messages) if start_time_s is None else float(start_time_s)
    # topic -> list of (message name, times, {signal: values})
    by_topic: dict[str, list[tuple[str, np.ndarray, dict[str, np.ndarray]]]] = {}
    owner: dict[str, tuple[str, int]] = {}  # signal -> (message, n samples) chosen
    for msg_name, sigs in messages.items():
        t = np.asarray(sigs.get(TIME, ()), dtype=float)
        if t.size == 0:
            continue
        for sig, values in sigs.items():
            if sig == TIME:
                continue
            if sig not in schema.SIGNALS:
                log.debug("CAN signal %s of %s is not in the schema, skipped", sig, msg_name)
                continue
            if sig not in owner or owner[sig][1] < t.size:
                owner[sig] = (msg_name, t.size)
    for msg_name, sigs in messages.items():
        t = np.asarray(sigs.get(TIME, ()), dtype=float)
        if t.size == 0:
            continue
        order = np.argsort(t, kind="stable") if np.any(np.diff(t) < 0) else None
        per_topic: dict[str, dict[str, np.ndarray]] = {}
        for sig, values in sigs.items():
            if sig == TIME or owner.get(sig, ("",))[0] != msg_name:
                continue
            v = np.asarray(values, dtype=float)
            per_topic.setdefault(schema.topic_of(sig), {})[sig] = v if order is None else v[order]
        if not per_topic:
            continue
        if (
            order is None
            and in_place
            and isinstance(sigs[TIME], np.ndarray)
            and sigs[TIME].dtype == np.float64
            and sigs[TIME].flags.writeable
        ):
            rel = t
            rel -= t0  # the same float64 subtraction as below, without the copy
        else:
            # one copy per message, shared by its topics
            rel = (t if order is None else t[order]) - t0
        for topic, cols in per_topic.items():
            by_topic.setdefault(topic, []).append((msg_name, rel, cols))

    measured = set(schema.CAN_MEASURED)
    out: dict[str, pd.DataFrame] = {}
    for topic, parts in by_topic.items():
        parts.sort(key=lambda p: (-sum(s in measured for s in p[2]), -p[1].size, -len(p[2]), p[0]))
        _base_name, base_t, base_cols = parts[0]
        columns: dict[str, np.ndarray] = {TIME: base_t, **base_cols}
        period = _median_period(base_t)
        for _name, t, cols in parts[1:]:
            other_period = _median_period(t)
            periodic = (
                np.isfinite(period) and np.isfinite(other_period) and other_period <= 2.0 * period
            )
            idx = (
                _nearest_within(base_t, t, 0.5 * period)
                if periodic
                else _last_at_or_before(base_t, t)
            )
            if idx is _PAIRED:
                # frame k of this message is the partner of base sample k: the column as it is
                # (a 1-hour log's column is 29 MB; its copy and index arrays cost more than it)
                for sig, v in cols.items():
                    columns[sig] = v if in_place else v.copy()
                continue
            valid = idx >= 0
            for sig, v in cols.items():
                col = np.full(base_t.size, np.nan)
                col[valid] = v[idx[valid]]
                columns[sig] = col
        topic_signals = schema.TOPICS_BY_NAME[topic].signal_names
        ordered = [TIME] + [s for s in topic_signals if s in columns]
        # copy=False: no consolidation copy of a 1-hour log's columns (pandas copy-on-write
        # keeps the arrays safe from later edits of the frame)
        out[topic] = pd.DataFrame({k: columns[k] for k in ordered}, copy=False)
    return out


def _median_period(t: np.ndarray) -> float:
    """Median sample interval [s] (of the first 100 000 intervals: enough, and O(1) in log size)."""
    if t.size < 2:
        return float("nan")
    d = np.diff(t[:100_001])
    d = d[d > 0]
    return float(np.median(d)) if d.size else float("nan")


#: :func:`_nearest_within`'s answer "sample k pairs with base sample k" (np.arange, not built)
_PAIRED = np.zeros(0, np.intp)
_PAIRED.flags.writeable = False


def _nearest_within(base_t: np.ndarray, t: np.ndarray, tolerance_s: float) -> np.ndarray:
    """Index into ``t`` of the sample nearest each ``base_t`` within ``tolerance_s``, else -1;
    :data:`_PAIRED` for ``arange(t.size)``."""
    if t.size == base_t.size and t.size and _max_abs_difference(t, base_t) <= tolerance_s:
        # One frame per SYNC cycle in both messages, none lost (the usual log): pair them cycle
        # by cycle, which is the match "nearest within half a period" is meant to find.
        return _PAIRED
    j = np.searchsorted(t, base_t)
    lo = np.clip(j - 1, 0, t.size - 1)
    hi = np.clip(j, 0, t.size - 1)
    pick = np.where(np.abs(t[hi] - base_t) < np.abs(t[lo] - base_t), hi, lo)
    return np.where(np.abs(t[pick] - base_t) <= tolerance_s, pick, -1)


def _max_abs_difference(a: np.ndarray, b: np.ndarray, block: int = 1 << 16) -> float:
    """``max(|a - b|)`` a block at a time (no temporaries of the arrays' length)."""
    out = 0.0
    for lo in range(0, a.size, block):
        d = a[lo : lo + block] - b[lo : lo + block]
        np.abs(d, out=d)
        m = float(d.max())
        if not m <= out:  # larger, or NaN (which np.max would give as well)
            if m != m:
                return m
            out = m
    return out


def _last_at_or_before(base_t: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Index into ``t`` of the last sample at or before each ``base_t``, else -1."""
    return np.searchsorted(t, base_t, side="right") - 1


def add_derived_signals(
    topics: dict[str, pd.DataFrame], params: Parameters, *, recompute_power: bool = False
) -> list[str]:
    """Add T_em and PMSM power to the drive topic where the log lacks them (in place).

    Returns the names of the signals added. Equations: ``T_em = K_e * i_q`` (eq. 1) and
    ``P = T_em * omega_HSS + 1.5 * R_s * i_q^2`` (shaft power plus q-axis copper loss, d-axis
    current held at zero by the drive).
    """
    drive = topics.get(schema.DRIVE.name)
    added: list[str] = []
    if drive is None:
        return added
    if "electromagnetic_torque_Nm" not in drive.columns and "iq_A" in drive.columns:
        drive["electromagnetic_torque_Nm"] = params.torque_constant_Nm_per_A * drive["iq_A"]
        added.append("electromagnetic_torque_Nm")
    have = {"electromagnetic_torque_Nm", "hss_speed_rad_s", "iq_A"} <= set(drive.columns)
    if have and (recompute_power or "pmsm_power_W" not in drive.columns):
        drive["pmsm_power_W"] = (
            drive["electromagnetic_torque_Nm"] * drive["hss_speed_rad_s"]
            + 1.5 * params.stator_resistance_ohm * drive["iq_A"] ** 2
        )
        added.append("pmsm_power_W")
    return added


def describe(loaded: LoadedLog) -> dict[str, Any]:
    """Small summary (topics, rows, duration) for log output and tests."""
    return {
        "path": loaded.path,
        "source": loaded.source,
        "topics": {k: len(v) for k, v in loaded.topics.items()},
        "duration_s": max(
            (float(df[TIME].iloc[-1]) for df in loaded.topics.values() if len(df)), default=0.0
        ),
    }
