"""``pals model``: every parameter, the geometry's equivalents and the natural frequencies.

JSON document (``--json``), keys kept stable for scripts and the golden test
(``tests/files/model.json``):

* ``parameters``: name -> {"value", "unit", "source" ("paper" | "chosen"), "description",
  "range" (the allowed values, e.g. ``"(0, 1]"``; ``--set`` and ``--model`` values outside it are
  refused), "range_reason" (the physics that sets its ends)};
* ``equivalent``: ``beta1_rad_per_rad``, ``beta2_m_per_rad``, ``beta3_m_per_rad``,
  ``beta1_over_beta2_rad_per_m``, ``beta3_over_beta2``, ``k_sd_eq_N_per_m`` (eq. 14),
  ``c_sd_eq_Ns_per_m`` (eq. 15), ``k_lss_eq_N_per_m`` (eq. 20), strut preload and free length;
* ``natural_frequencies_hz``: ``sprung_hz``, ``unsprung_hz``, ``shaft_motor_hz``, damping ratios,
  and the 3-DOF backlash-closed set (see :mod:`drake_systems.model_summary`).
"""

from __future__ import annotations

import click

from analysis import jsondoc
from analysis.errors import ConfigError
from pals_cli.errors import clean_errors

#: Named models: ``--model NAME`` wherever ``--model FILE`` is taken. "calibrated": the
#: Table III calibration shipped with pals (rebuilt by ``python -m drake_systems.table3_fit``).
NAMED_MODELS = {"calibrated": "calibrated_model.json"}


def model_path(text: str, option: str = "--model") -> str:
    """The parameter file ``text`` names: a named model (:data:`NAMED_MODELS`) -> its shipped
    file, anything else the path itself; a missing file is a one-line ConfigError."""
    from pathlib import Path

    import analysis

    if text in NAMED_MODELS and not Path(text).is_file():
        path = Path(analysis.__file__).resolve().parent / NAMED_MODELS[text]
        if not path.is_file():
            raise ConfigError(
                f"{option} {text}: the shipped model {path} is missing "
                "(rebuild: python -m drake_systems.table3_fit)"
            )
        return str(path)
    if not Path(text).is_file():
        raise ConfigError(f"{option} {text}: no such file")
    return text


def strict_json(doc) -> str:
    """``doc`` as standard JSON (an infinite A/alpha without a backlash gap is null)."""
    return jsondoc.dumps(doc, indent=2)


def parse_set(items) -> dict[str, float]:
    """``--set NAME=VALUE`` items -> overrides; a bad name or value is a one-line ConfigError."""
    from analysis.parameters import parse_overrides

    try:
        return parse_overrides(list(items))
    except KeyError as exc:
        # (the parameter check names its source, "--set: ...", itself)
        raise ConfigError(f"{exc.args[0]} (see `pals model` for the names)") from None
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def model_document(overrides: dict[str, float] | None = None) -> dict:
    """The ``pals model --json`` document for the default parameters with ``overrides``."""
    from analysis.parameters import Parameters
    from drake_systems.model_summary import model_summary

    params = Parameters().with_overrides(overrides or {}, source="--set")
    doc = model_summary(params)
    for row in params.table():
        doc["parameters"][row["name"]].update(range=row["range"], range_reason=row["range_reason"])
    return doc


def render_text(doc: dict) -> str:
    """Human-readable form of :func:`model_document`."""
    lines = ["Parameters (source: paper = Tables I/II and Section II, chosen = ours)"]
    rows = doc["parameters"]
    width = max(len(n) for n in rows)
    for name, row in rows.items():
        lines.append(
            f"  {name:<{width}}  {row['value']:>14.6g} {row['unit']:<12} {row['source']:<6}  "
            f"range {row['range']}"
        )
    eq = doc["equivalent"]
    lines += [
        "",
        "Geometry at static equilibrium (eq. 12, 14, 15, 20)",
        f"  beta1 = d theta_RC / d theta_LW   {eq['beta1_rad_per_rad']:10.4f} rad/rad",
        f"  beta2 = d l_s / d theta_LW        {eq['beta2_m_per_rad']:10.4f} m/rad",
        f"  beta3 = d l_SD / d theta_LW       {eq['beta3_m_per_rad']:10.4f} m/rad",
        f"  beta1 / beta2                     {eq['beta1_over_beta2_rad_per_m']:10.4f} rad/m",
        f"  beta3 / beta2                     {eq['beta3_over_beta2']:10.4f}",
        f"  k_SD^eq (eq. 14)                  {eq['k_sd_eq_N_per_m']:10.1f} N/m   (paper 57986)",
        f"  c_SD^eq (eq. 15)                  {eq['c_sd_eq_Ns_per_m']:10.1f} N*s/m (paper 2029)",
        f"  k_LSS^eq (eq. 20)                 {eq['k_lss_eq_N_per_m']:10.1f} N/m   (paper 211200)",
        f"  strut preload                     {eq['strut_preload_N']:10.1f} N",
    ]
    curvature = rows["linkage_curvature"]["value"]
    if curvature != 1.0:  # the equivalents are at equilibrium, where the curvature keeps them
        lines.append(
            f"  linkage curvature c               {curvature:10.4f}       (1: the declared "
            "four-bar, 0: linear in the deflection)"
        )
    nf = doc["natural_frequencies_hz"]
    closed = ", ".join(f"{f:.3f}" for f in nf["backlash_closed_hz"])
    lines += [
        "",
        "Natural frequencies of the linearised passive quarter car",
        f"  sprung (body)                     {nf['sprung_hz']:10.3f} Hz  "
        f"(zeta {nf['sprung_damping_ratio']:.3f})",
        f"  unsprung (wheel hop)              {nf['unsprung_hz']:10.3f} Hz  "
        f"(zeta {nf['unsprung_damping_ratio']:.3f})",
        f"  shaft-motor sqrt(k_LSS/J_m)       {nf['shaft_motor_hz']:10.3f} Hz",
        f"  3-DOF with backlash closed        {closed} Hz",
    ]
    return "\n".join(lines)


def run_model(set_items, as_json: bool) -> str:
    """Command body (kept apart from click so other options can extend it): the text to print."""
    doc = model_document(parse_set(set_items))
    return strict_json(doc) if as_json else render_text(doc)


@click.command()
@click.option("--json", "as_json", is_flag=True, help="Print the JSON document instead of tables.")
@click.option(
    "--set",
    "set_items",
    multiple=True,
    metavar="NAME=VALUE",
    help="Override a parameter (repeatable), e.g. --set backlash_half_gap_rad=0.02.",
)
@click.option(
    "--controller",
    is_flag=True,
    help="Print the H-inf controllers' gains at 0.1/0.5/2/5/20 Hz and the backlash epsilon "
    "instead.",
)
@click.option(
    "--figures",
    "figures_dir",
    default=None,
    metavar="DIR",
    help="With --controller: write DIR/controller_bode.png and DIR/epsilon.png.",
)
@clean_errors
def model(
    as_json: bool,
    set_items: tuple[str, ...],
    controller: bool = False,
    figures_dir: str | None = None,
) -> None:
    """Every model parameter, the geometry's derived equivalents and the natural frequencies."""
    if controller:  # the H-inf schemes (numpy + python-control, no pydrake)
        from pals_cli import controller_info

        overrides = parse_set(set_items)
        doc = controller_info.controller_document(overrides)
        click.echo(strict_json(doc) if as_json else controller_info.render_text(doc))
        for path in controller_info.write_figures(overrides, figures_dir) if figures_dir else ():
            click.echo(f"wrote {path}", err=True)
        return
    click.echo(run_model(set_items, as_json))
