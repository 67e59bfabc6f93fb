"""``pals residual``: replay a measured log, name the effect the model misses, error before/after.

Never imports pydrake: the log is loaded by ``can_bridge.logfiles``, the replay is
``drake_systems.replay`` (numba), the search ``drake_systems.identify``.
"""

from __future__ import annotations

import json
import math

import click

from pals_cli.errors import clean_errors, problems_printed_once


def _num(x: float) -> str:
    return "nan" if not math.isfinite(x) else f"{x:.4f}"


@click.command("residual")
@click.argument("log_path", metavar="LOG", type=click.Path(dir_okay=True), required=False)
@click.option("--json", "as_json", is_flag=True, help="Print the result as JSON to stdout.")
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
@click.option("--list", "list_only", is_flag=True, help="List the candidate effects and exit.")
@clean_errors
def residual(log_path, as_json, figures, save_model, candidates, model_file, substeps, list_only):
    """Replay LOG (.mcap or a CAN log in the rig schema) through the model and trace its residual.

    The road from the cam encoder and the measured current drive the model; the declared
    values are refined within a few %; every candidate effect is screened on the whole log and
    the best are fitted and judged by two-fold cross-validation over interleaved blocks of it;
    significant ones are added greedily (up to two), each only if it lowers the whole-log
    error. Errors are the residual RMS normalised by the measured RMS, averaged over the
    measured signals.
    """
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
            result = residual_of(
                load_log(log_path),
                declared=declared,
                candidates=names,
                substeps=substeps,
                progress=progress,
            )
    except KeyError as exc:
        raise ConfigError(str(exc.args[0] if exc.args else exc)) from None
    for w in result.data.warnings:
        click.echo(f"warning: {w}", err=True)
    if as_json:
        click.echo(json.dumps(result.as_json(), indent=2))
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
