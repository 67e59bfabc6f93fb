"""``pals demo``: simulate the passive scheme on the 2 Hz harmonic road and print its metrics.

The first command of the README's two-command set-up: it shows the whole chain (Drake Diagram
-> MCAP file -> metrics read back from that file) in a few seconds, then the same case with the
shipped calibrated model (``--model calibrated``) and the paper's passive figures side by side.
"""

from __future__ import annotations

import sys
from pathlib import Path

import click

from pals_cli.errors import clean_errors

DEMO_DURATION_S = 4.0  #: 0.5 s ramp + settling + 2 s of steady state
#: metric window [s]: after the road's 0.5 s ramp and the start transient (body mode ~2 Hz,
#: zeta ~0.18 decays by e^-2 within ~1 s), the last 2 s are steady 2 Hz motion
METRIC_WINDOW_S = (2.0, 4.0)


def demo_report(path: Path):
    """The report library's metrics of the demo file over :data:`METRIC_WINDOW_S`."""
    from pals_cli.report import report_logs

    report = report_logs([path], window=METRIC_WINDOW_S)
    if report.problems:
        from analysis.errors import PalsError

        raise PalsError("; ".join(report.problems))
    return report


@click.command()
@click.option(
    "--out",
    default="out/demo-passive-harmonic.mcap",
    show_default=True,
    metavar="FILE.mcap",
    help="Where to write the demo's MCAP file.",
)
@clean_errors
def demo(out: str) -> None:
    """Simulate the passive rig on the 2 Hz, 2.75 cm harmonic road and print its metrics."""
    from analysis.roads import parse_road
    from drake_systems.simulate import SimulationConfig, check_output_path
    from pals_cli.simulate import run, summary_line

    out_path = Path(out)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    check_output_path(out_path)
    config = SimulationConfig(
        scheme="passive", road=parse_road("harmonic"), duration_s=DEMO_DURATION_S
    )
    result = run(config, out_path, show_progress=sys.stderr.isatty())
    click.echo(summary_line(config, result, out_path))
    from analysis.report import metric_rows

    report = demo_report(out_path)
    lo, hi = report.logs[0].window_s
    click.echo(
        "passive, 2 Hz harmonic road, 2.75 cm peak-to-peak; "
        f"metrics of {out_path} over {lo:g}-{hi:g} s:"
    )
    for desc, unit, cells in metric_rows(report):
        click.echo(f"  {desc:<52} {cells[0]:>10} {unit}")
    from analysis.paper import TABLE3
    from pals_cli.model import model_path

    calibrated = model_path("calibrated")
    cal_path = out_path.with_name(out_path.stem + "-calibrated" + out_path.suffix)
    cal_config = SimulationConfig(
        scheme="passive",
        road=parse_road("harmonic"),
        duration_s=DEMO_DURATION_S,
        model_file=calibrated,
    )
    run(cal_config, cal_path, show_progress=sys.stderr.isatty())
    cal = demo_report(cal_path).logs[0].metrics
    dec = report.logs[0].metrics
    click.echo("")
    click.echo(
        f"declared model, calibrated model (--model calibrated, {cal_path}) over {lo:g}-{hi:g} s, "
        "and the paper's Table III (passive, 1 s of the rig's record):"
    )
    click.echo(f"  {'':<36} {'declared':>10} {'calibrated':>11} {'paper':>8}")
    for key, label in (
        ("sprung_acceleration_rms_m_s2", "sprung acceleration RMS [m/s^2]"),
        ("suspension_deflection_rms_mm", "deflection variation RMS [mm]"),
    ):
        click.echo(
            f"  {label:<36} {dec[key]:>10.2f} {cal[key]:>11.2f} "
            f"{TABLE3['harmonic'][key]['passive']:>8.2f}"
        )
    import json

    from analysis.table3 import calibration_summary
    from analysis.table3_text import calibration_lines

    for line in calibration_lines(calibration_summary(json.loads(Path(calibrated).read_text()))):
        click.echo(f"  calibrated model: {line}")
    click.echo("  every Table III figure beside the paper's: pals table3 --calibrated")
