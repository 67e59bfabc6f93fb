"""``pals demo``: simulate the passive scheme on the 2 Hz harmonic road and print its metrics.

The first command of the README's two-command set-up: it shows the whole chain (Drake Diagram
-> MCAP file -> metrics read back from that file) in a few seconds.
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
    from analysis.report import build_report

    report = build_report([str(path)], window=METRIC_WINDOW_S)
    if report.problems:
        from analysis.errors import PalsError

        raise PalsError("; ".join(report.problems))
    return report


@click.command()
@click.option("--out", default="out/demo-passive-harmonic.mcap", show_default=True, metavar="FILE.mcap",
              help="Where to write the demo's MCAP file.")
@clean_errors
def demo(out: str) -> None:
    """Simulate the passive rig on the 2 Hz, 2.75 cm harmonic road and print its metrics."""
    from pals_cli.simulate import run, summary_line
    from drake_systems.road import parse_road
    from drake_systems.simulate import SimulationConfig, check_output_path

    out_path = Path(out)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    check_output_path(out_path)
    config = SimulationConfig(scheme="passive", road=parse_road("harmonic"), duration_s=DEMO_DURATION_S)
    result = run(config, out_path, show_progress=sys.stderr.isatty())
    click.echo(summary_line(config, result, out_path))
    from analysis.report import metric_rows

    report = demo_report(out_path)
    lo, hi = report.logs[0].window_s
    click.echo(f"passive, 2 Hz harmonic road, 2.75 cm peak-to-peak; metrics of {out_path} over {lo:g}-{hi:g} s:")
    for desc, unit, cells in metric_rows(report):
        click.echo(f"  {desc:<52} {cells[0]:>10} {unit}")
    click.echo("  (paper, Table III, passive: acceleration RMS 2.70 m/s^2, deflection variation RMS 8.6 mm)")
