"""``pals residual``: replay a measured log, name the effect the model misses, error before/after.

Never imports pydrake: the log is loaded by ``can_bridge.logfiles``, the replay is
``drake_systems.replay`` (numba), the search ``drake_systems.identify``.
"""

from __future__ import annotations

import json
import math
import os
import sys

import click

from pals_cli.errors import clean_errors, problems_printed_once

#: A log whose signals miss more than this many sample periods (and at least GAP_MIN_S) has a
#: gap: linear interpolation across it would feed the replay a made-up road and current, so only
#: the longest stretch without one is replayed. Random frame loss of 1 % drops 4 consecutive
#: frames of a message about once in 10^8 samples.
GAP_PERIODS = 4.0
GAP_MIN_S = 0.025
#: The finest sample step [s] a rig log can have: the schema's SYNC is at most 1 kHz (half its
#: period leaves room for jitter). A finer step is the same frames logged twice, and would make
#: the replay's grid (and its cost) many times the log's.
MIN_STEP_S = 0.5e-3


def blas_threads_sleep() -> None:
    """OpenBLAS's worker threads sleep as soon as a product is done (``OPENBLAS_THREAD_TIMEOUT``
    4: 2^4 cycles, unless the user set it) instead of spinning on, as by default: the replays
    keep both cores busy and a spinning BLAS thread takes CPU from them. The threads and their
    split of the products stay, so the results are the same bit for bit
    (docs/residual-speed.md). Effective only before numpy is loaded."""
    if "numpy" not in sys.modules:
        os.environ.setdefault("OPENBLAS_THREAD_TIMEOUT", "4")


def _num(x: float) -> str:
    return "nan" if not math.isfinite(x) else f"{x:.4f}"


def _replayed_signals(loaded) -> list[str]:
    """The signals ``identify.prepare`` takes from the log: road, current (or the torque
    commands when no current is logged) and the measured outputs."""
    from drake_systems.replay import OUTPUT_NAMES

    current = "iq_A" if loaded.has_signal("iq_A") else "target_torque_Nm"
    return [s for s in ("road_position_m", current, *OUTPUT_NAMES) if loaded.has_signal(s)]


def gap_free_stretch(loaded) -> tuple[float, float, list[tuple[float, float]]] | None:
    """The longest stretch [t0, t1] [s from the log's first sample] in which no replayed signal
    has a gap (a step longer than ``GAP_PERIODS`` of its median period and ``GAP_MIN_S``), and
    the gaps [(last sample before, first after)]; None when there is no gap."""
    import numpy as np

    from analysis.schema import TIME

    gaps, starts, ends = [], [], []
    for name in _replayed_signals(loaded):
        df = loaded.signal(name)
        t = df[TIME].to_numpy(float)[np.isfinite(df[name].to_numpy(float))]
        if t.size < 3:
            continue
        d = np.diff(t)
        limit = max(GAP_PERIODS * float(np.median(d)), GAP_MIN_S)
        starts.append(t[0])
        ends.append(t[-1])
        gaps += [(float(t[i]), float(t[i + 1])) for i in np.flatnonzero(d > limit)]
    if not gaps:
        return None
    merged: list[list[float]] = []
    for a, b in sorted(gaps):  # the gaps of all signals, overlapping ones as one
        if merged and a <= merged[-1][1]:
            merged[-1][0], merged[-1][1] = min(merged[-1][0], a), max(merged[-1][1], b)
        else:
            merged.append([a, b])
    edges, lo = [], max(starts)
    for a, b in merged:  # the stretches between them
        edges.append((lo, a))
        lo = max(lo, b)
    edges.append((lo, min(ends)))
    t0, t1 = max(edges, key=lambda e: e[1] - e[0])
    return t0, t1, [(a, b) for a, b in merged]


def check_step(loaded) -> None:
    """LogFormatError (one line) when the road's median sample step, the replay's grid, is
    finer than ``MIN_STEP_S``."""
    import numpy as np

    from analysis.errors import LogFormatError
    from analysis.schema import TIME

    road = loaded.signal("road_position_m")
    if road is None or len(road) < 2:
        return  # identify.prepare says what is missing
    t = road[TIME].to_numpy(float)[np.isfinite(road["road_position_m"].to_numpy(float))]
    step = float(np.median(np.diff(t))) if t.size >= 2 else float("nan")
    if step < MIN_STEP_S:
        raise LogFormatError(
            f"{loaded.path}: road samples {step * 1e3:.3g} ms apart (median), finer than the "
            f"schema's fastest SYNC (1 kHz) allows: the same frames logged twice?"
        )


def _cut(loaded, t0: float, t1: float) -> None:
    """Keep only the samples of every topic within [t0, t1] (in place)."""
    from analysis.schema import TIME

    for name, df in loaded.topics.items():
        keep = (df[TIME] >= t0) & (df[TIME] <= t1)
        loaded.topics[name] = df.loc[keep].reset_index(drop=True)


#: ``current_input`` is reported (and warned of) when the drive ran in one of the modes of
#: ``identify.DRIVE_LOOP_MODES``, power stage on, for at least this share of the judged window [1]
LOOP_MODE_FRACTION = 0.1


def current_input(result) -> dict | None:
    """``{"drive_mode", "drive_mode_name", "mode_signal", "fraction", "reason"}`` when the log's
    drive ran, operation enabled, in a mode of ``identify.DRIVE_LOOP_MODES`` for at least
    ``LOOP_MODE_FRACTION`` of the judged window (the replay's grid after the warm-up; the mode
    of each sample's period, ``ReplayData.drive_mode``); else None."""
    import numpy as np

    from drake_systems.identify import DRIVE_LOOP_MODES, warmup_samples

    d = result.data
    if d.drive_mode is None:
        return None
    mode = d.drive_mode[warmup_samples(d.time_s.size, d.dt_s) :]
    looped = np.isin(mode, list(DRIVE_LOOP_MODES))
    fraction = float(np.count_nonzero(looped)) / max(mode.size, 1)
    if fraction < LOOP_MODE_FRACTION:
        return None
    codes, counts = np.unique(mode[looped], return_counts=True)
    code = int(codes[np.argmax(counts)])
    label = DRIVE_LOOP_MODES[code]
    return {
        "drive_mode": code,
        "drive_mode_name": label,
        "mode_signal": d.drive_mode_signal,
        "fraction": fraction,
        "reason": f"the drive ran in {label.replace('_', ' ')} (mode {code}) for "
        f"{fraction * 100:.0f} % of the judged window: its own speed loop shapes the current "
        "within each sample period, which the replay's input (the logged current, linear "
        "between samples) misses; motor-side findings (hss_friction, hss_damping, "
        "gearbox_efficiency) may come from that, not from the rig",
    }


def low_confidence(result) -> dict | None:
    """``{"judged_s", "needed_s", "reason"}`` when the log judged (after the warm-up) is shorter
    than ``identify.MIN_BLOCKS`` cross-validation blocks of ``identify.MIN_BLOCK_S`` (2 s; a 1 s
    log judges 0.85 s): the folds then hold too little of the road's slow modes to judge by;
    else None."""
    from drake_systems.identify import MIN_BLOCK_S, MIN_BLOCKS, warmup_samples

    d = result.data
    judged_s = (d.time_s.size - warmup_samples(d.time_s.size, d.dt_s)) * d.dt_s
    needed_s = MIN_BLOCKS * MIN_BLOCK_S
    if judged_s >= needed_s:
        return None
    return {
        "judged_s": judged_s,
        "needed_s": needed_s,
        "reason": f"only {judged_s:.2f} s judged after the warm-up: fewer than {MIN_BLOCKS} "
        f"cross-validation blocks of {MIN_BLOCK_S:g} s",
    }


@click.command("residual")
@click.argument("log_path", metavar="LOG", type=click.Path(dir_okay=True), required=False)
@click.option(
    "--json",
    "as_json",
    is_flag=True,
    help="Print the result as JSON to stdout; a log too short to judge (under 2 s after the "
    "warm-up) adds `low_confidence` (judged_s, needed_s, reason); a log whose drive ran in a "
    "position or velocity mode (its own loops shaping the current between the samples) for "
    f"{LOOP_MODE_FRACTION * 100:g} % or more of the judged window adds `current_input` "
    "(drive_mode, drive_mode_name, mode_signal, fraction, reason).",
)
@click.option(
    "--figures",
    metavar="DIR",
    type=click.Path(file_okay=False),
    help="Write residual diagnostics (overlay, PSD, whiteness, cross-correlation) per signal "
    "into DIR.",
)
@click.option(
    "--save-model",
    metavar="FILE",
    type=click.Path(dir_okay=False),
    help="Write the model with the findings added (`pals simulate --model FILE` reads it).",
)
@click.option(
    "--candidates",
    metavar="A,B,...",
    help="Candidate effects to try (default: all; `pals residual --list` names them). "
    "A sensor effect may name its channel: sensor_delay:hss_speed_rad_s.",
)
@click.option(
    "--model",
    "model_file",
    metavar="NAME|FILE",
    help="Start from this model instead of the declared one: a parameter file "
    "(`--save-model`, `pals model --json`) or `calibrated` (the shipped one).",
)
@click.option(
    "--substeps",
    type=click.IntRange(1, 50),
    default=None,
    help="RK4 steps per log sample in the replay (default: a step of at most 1 ms, "
    "5 at the rig's 200 Hz).",
)
@click.option(
    "--channel",
    metavar="NAME",
    help="Of a CAN log of several interfaces, replay this channel's frames (e.g. can0); "
    "without it, the one the rig's TPDOs are on.",
)
@click.option("--list", "list_only", is_flag=True, help="List the candidate effects and exit.")
@clean_errors
def residual(
    log_path, as_json, figures, save_model, candidates, model_file, substeps, channel, list_only
):
    """Replay LOG (.mcap or a CAN log in the rig schema) through the model and trace its residual.

    The road from the cam encoder and the measured current drive the model; the declared
    values are refined within a few %; every candidate effect is screened on the whole log and
    the best are fitted and judged by two-fold cross-validation over interleaved blocks of it;
    significant ones are added greedily (up to two), each only if it lowers the whole-log
    error. Errors are the residual RMS normalised by the measured RMS, averaged over the
    measured signals. A log with a gap (signals missing for more than 4 sample periods and
    25 ms) is replayed over its longest stretch without one; a warning names the gap. A log
    whose drive ran its own speed loop (a CiA 402 position or velocity mode) for 10 % or more of
    the judged window gets a warning: the logged current misses what that loop does between
    the samples, and motor-side findings may come from that.
    """
    blas_threads_sleep()
    from analysis.errors import ConfigError
    from drake_systems.effects import CANDIDATE_NAMES, PLANT_EFFECTS, sensor_effect

    if list_only:
        for name in CANDIDATE_NAMES:
            eff = PLANT_EFFECTS.get(name) or sensor_effect(name, "<signal>")
            pars = ", ".join(f"{p.name} [{p.lower:g}, {p.upper:g}]" for p in eff.parameters)
            click.echo(f"{name:<22s} {pars}\n    {eff.signature}")
        return
    if log_path is None:
        raise ConfigError("pals residual: give a LOG (or --list for the candidate effects)")
    from can_bridge.logfiles import load_log
    from drake_systems.identify import load_model_file, residual_of
    from pals_cli.model import model_path

    names = [c for c in candidates.split(",")] if candidates else None
    if names is not None and not any(n.strip() for n in names):
        raise ConfigError("--candidates: give at least one effect name")
    progress = None if as_json else (lambda msg: click.echo(msg, err=True))
    declared = load_model_file(model_path(model_file)) if model_file else None
    try:
        with problems_printed_once():  # the log's problems are in result.data.warnings
            loaded = load_log(log_path, channel=channel)
        check_step(loaded)
        stretch = gap_free_stretch(loaded)
        if stretch is not None:
            t0, t1, gaps = stretch
            (a, b), more = max(gaps, key=lambda g: g[1] - g[0]), len(gaps) - 1
            loaded.warnings.append(
                f"{log_path}: no samples for {b - a:.3f} s at {a:.3f} s"
                + (f" (and {more} more gaps)" if more else "")
                + f"; replaying the longest stretch without a gap, {t0:.3f}-{t1:.3f} s"
            )
            _cut(loaded, t0, t1)
        with problems_printed_once():
            result = residual_of(
                loaded,
                declared=declared,
                candidates=names,
                substeps=substeps,
                progress=progress,
            )
    except KeyError as exc:
        raise ConfigError(str(exc.args[0] if exc.args else exc)) from None
    low = low_confidence(result)
    looped = current_input(result)
    for w in (
        result.data.warnings
        + ([f"low confidence: {low['reason']}"] if low else [])
        + ([f"current input: {looped['reason']}"] if looped else [])
    ):
        click.echo(f"warning: {w}", err=True)
    if as_json:
        doc = result.as_json()
        if low:
            doc["low_confidence"] = low
        if looped:
            doc["current_input"] = looped
        click.echo(json.dumps(doc, indent=2))
    else:
        _print(result)
    if save_model:
        from drake_systems.identify import save_model_file

        click.echo(f"model: {save_model_file(result, save_model)}", err=True)
    if figures:
        from analysis.residual import write_candidate_figure, write_figures
        from drake_systems.identify import MIN_RMS_REDUCTION, MIN_SCORE

        paths = write_figures(
            figures, result.diagnostics_before, result.diagnostics_after, title=str(log_path)
        )
        paths.append(
            write_candidate_figure(figures, result.candidates, MIN_SCORE, MIN_RMS_REDUCTION)
        )
        for path in paths:
            click.echo(f"figure: {path}", err=True)


def _print(result) -> None:
    d = result.data
    click.echo(
        f"replayed {d.time_s[-1]:.2f} s at {1.0 / d.dt_s:.0f} Hz (current: {d.current_source}), "
        f"{result.n_replays} replays in {result.wall_time_s:.1f} s"
    )
    click.echo(
        "refinement (declared values within a few %): "
        + ", ".join(f"{k} = {v:.6g}" for k, v in result.refinement.items())
    )
    if result.findings:
        click.echo("findings (in the order added):")
        for f in result.findings:
            pars = ", ".join(f"{k} = {v:.6g}" for k, v in f["parameters"].items())
            ci = ", ".join(
                f"{k} in [{v[0]:.4g}, {v[1]:.4g}]"
                for k, v in (f.get("interval") or {}).items()
                if v
            )
            label = f["effect"] + (f":{f['channel']}" if f.get("channel") else "")
            click.echo(
                f"  {label:<22s} {pars}  error after {_num(f['error_after'])}  "
                f"score {f['score']:.3f}"
            )
            if ci:
                click.echo(f"      95 % interval: {ci}")
            ru = f.get("runner_up")
            if ru:
                what = "ambiguous with" if f.get("ambiguous") else "runner-up"
                rp = ", ".join(f"{k} = {v:.6g}" for k, v in ru["parameters"].items())
                click.echo(f"      {what}: {ru['effect']} ({rp}) score {ru['score']:.3f}")
    else:
        click.echo("findings: none significant (the declared model, refined, explains the log)")
    click.echo(
        f"{'signal':<28s} {'error before':>12s} {'error after':>12s} {'whiteness out (after)':>22s}"
    )
    for name, s in result.signals.items():
        w = result.diagnostics_after.get(name)
        white = f"{w.whiteness_fraction_outside:.0%}" if w else "-"
        click.echo(
            f"{name:<28s} {_num(s['error_before']):>12s} {_num(s['error_after']):>12s} {white:>22s}"
        )
    click.echo(
        f"{'total (mean)':<28s} {_num(result.error_before):>12s} {_num(result.error_after):>12s}"
    )
