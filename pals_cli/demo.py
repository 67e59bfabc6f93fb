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


def metrics_from_log(path: Path, window_s=METRIC_WINDOW_S) -> list[tuple[str, float, str]]:
    """(label, value, unit) rows computed from the MCAP file as written.

    Uses the report library (``analysis.metrics``) when it is there, else RMS of the sprung
    acceleration and of the suspension deflection increment by numpy.
    """
    from analysis.mcap_io import read_mcap

    log = read_mcap(path)
    body, susp = log.topics["/rig/body"], log.topics["/rig/suspension"]
    lo, hi = window_s
    rows = []
    b = body[(body.time_s >= lo) & (body.time_s <= hi)]
    s = susp[(susp.time_s >= lo) & (susp.time_s <= hi)]
    acc = b["sprung_acceleration_m_s2"].to_numpy()
    dl = s["suspension_deflection_m"].to_numpy()
    rows.append(("sprung mass vertical acceleration (RMS)", float((acc**2).mean() ** 0.5), "m/s^2"))
    rows.append(("suspension deflection variation (RMS)", float(((dl - dl.mean()) ** 2).mean() ** 0.5) * 1e3, "mm"))
    return rows


def _metrics_text(path: Path) -> str | None:
    """The report library's text for the demo file, or None when it is not available."""
    try:
        from analysis import report  # noqa: F401  (H3's report library, when present)
    except ImportError:
        return None
    fn = getattr(report, "metrics_text", None)
    if fn is None:
        return None
    return fn(path)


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
    text = _metrics_text(out_path)
    if text is None:
        lo, hi = METRIC_WINDOW_S
        click.echo(f"passive, 2 Hz harmonic road, 2.75 cm peak-to-peak, metrics over {lo:g}-{hi:g} s:")
        for label, value, unit in metrics_from_log(out_path):
            click.echo(f"  {label:<42} {value:8.3f} {unit}")
        click.echo("  (paper, Table III passive: 2.70 m/s^2 and 8.6 mm)")
    else:
        click.echo(text)
