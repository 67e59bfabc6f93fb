"""PNG figures of the H-inf controllers (``pals model --controller --figures DIR``) and of the
backlash describing function (matplotlib, Agg). Pure plotting: the numbers come from
``drake_systems.hinf`` / ``drake_systems.backlash_df`` as arrays."""

from __future__ import annotations

import os
from typing import Mapping, Sequence

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def controller_bode_figure(
    freqs_hz: Sequence[float],
    responses: Mapping[str, Mapping[str, np.ndarray]],
    path: str,
    band_hz: tuple[float, float] = (0.5, 5.0),
) -> str:
    """Bode magnitude/phase of each controller channel.

    ``responses``: scheme label -> {channel label (with unit): complex response array}. One
    column per scheme (the channels have different units), magnitude in dB of the physical gain.
    """
    plt = _plt()
    f = np.asarray(freqs_hz, dtype=float)
    n = len(responses)
    fig, axes = plt.subplots(2, n, figsize=(6.0 * n, 6.5), sharex=True, squeeze=False)
    for col, (scheme, channels) in enumerate(responses.items()):
        mag_ax, ph_ax = axes[0, col], axes[1, col]
        for label, h in channels.items():
            h = np.asarray(h)
            mag_ax.semilogx(f, 20 * np.log10(np.abs(h)), label=label)
            ph_ax.semilogx(f, np.degrees(np.unwrap(np.angle(h))), label=label)
        for ax in (mag_ax, ph_ax):
            ax.axvspan(*band_hz, color="0.9", zorder=0)
            ax.grid(True, which="both", alpha=0.3)
        mag_ax.set_title(
            f"H-inf controller, {scheme} scheme (shaded: {band_hz[0]:g}-{band_hz[1]:g} Hz)"
        )
        mag_ax.set_ylabel("gain [dB of the physical unit ratio]")
        ph_ax.set_ylabel("phase [deg]")
        ph_ax.set_xlabel("frequency [Hz]")
        mag_ax.legend(fontsize=8)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def epsilon_figure(
    ratio: np.ndarray, eps: np.ndarray, path: str, tuned: float, interval: tuple[float, float]
) -> str:
    """epsilon(A/alpha) with the paper's A/alpha interval and the hand-tuned value."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    ax.plot(ratio, eps, label="dead-zone describing function N_A/k_LSS")
    ax.axvspan(
        *interval,
        color="0.85",
        label=f"A/alpha from the current limits ({interval[0]:.2f}-{interval[1]:.2f})",
    )
    ax.axhline(tuned, color="C3", ls="--", label=f"hand-tuned epsilon = {tuned:g} (rig)")
    ax.set_xlabel("A / alpha [1]")
    ax.set_ylabel("epsilon [1]")
    ax.set_ylim(0, 1)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
