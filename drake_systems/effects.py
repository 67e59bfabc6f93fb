"""The candidate-effect library of ``pals residual``: physical effects the declared model may miss.

Each :class:`Effect` is a parametrised change of the model: plant effects set fields of
:class:`~analysis.parameters.Parameters` (each default leaves the declared model unchanged),
sensor effects act on one predicted output channel (never on the Diagram). Every effect states
its physical signature. Bounds are physical ranges (a fit outside them is not the effect);
``scale`` is a typical size that conditions the least-squares problem. Sensor effects are per
channel (``sensor_delay:sprung_acceleration_m_s2``); their parameters are
``sensor.<signal>.delay_s`` / ``.gain`` / ``.offset`` (SI), kept under ``"sensors"`` in a
saved model. :data:`REFINEMENT`: the declared values fitted within a band before and with every
candidate. Ranges and bands, and why: docs/residual.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

PLANT, SENSOR = "plant", "sensor"


@dataclass(frozen=True)
class EffectParameter:
    """One fitted quantity: ``name`` (Parameters field or ``sensor.<signal>.<kind>``), SI bounds."""

    name: str
    lower: float
    upper: float
    scale: float
    initial: float | None = None  #: None: start from the model's current value


@dataclass(frozen=True)
class Effect:
    name: str
    kind: str  #: PLANT or SENSOR
    parameters: tuple[EffectParameter, ...]
    signature: str
    #: sensor effects: the output channel (schema name) it applies to
    channel: str | None = None

    @property
    def label(self) -> str:
        return self.name if self.channel is None else f"{self.name}:{self.channel}"


def _plant(name, field, lower, upper, scale, signature, initial=None):
    return Effect(name, PLANT, (EffectParameter(field, lower, upper, scale, initial),), signature)


#: Plant effects, by name (friction, strut, backlash and gearbox candidates, and the HSS losses
#: of eq. (2)).
PLANT_EFFECTS: dict[str, Effect] = {
    e.name: e
    for e in (
        _plant(
            "rail_friction",
            "rail_friction_N",
            0.0,
            1000.0,
            20.0,
            "Coulomb force on the carriage: flattened sprung acceleration at velocity reversals, "
            "odd harmonics, less body motion near the 1-2 Hz body mode",
            initial=0.0,
        ),
        _plant(
            "suspension_friction",
            "suspension_friction_N",
            0.0,
            1000.0,
            20.0,
            "Coulomb force on the deflection: stick at deflection-rate reversals "
            "(flat tops of l_s), odd harmonics in l_s, stiffer-looking suspension at small "
            "amplitude",
            initial=0.0,
        ),
        _plant(
            "damper_asymmetry",
            "strut_damping_asymmetry",
            -0.9,
            0.9,
            0.1,
            "rebound != compression damping: even harmonics, a mean shift of the deflection "
            "(damper jacking), asymmetric acceleration peaks",
            initial=0.0,
        ),
        _plant(
            "spring_nonlinearity",
            "strut_progressive_stiffness_N_per_m3",
            0.0,
            1.0e11,
            1.0e8,
            "progressive spring / bump stop: residual grows with the deflection amplitude as its "
            "cube (3rd harmonic), resonance frequency rising with amplitude",
            initial=0.0,
        ),
        _plant(
            "backlash_gap",
            "backlash_half_gap_rad",
            0.0005,
            0.05,
            0.002,
            "dead zone between motor and rocker: LSS-angle residual steps at torque reversals, "
            "spikes in sprung acceleration at the impacts",
        ),
        _plant(
            "gearbox_efficiency",
            "gearbox_efficiency",
            0.3,
            1.0,
            0.05,
            "power-flow dependent torque loss: the actuator residual differs between motoring and "
            "generating half-cycles",
        ),
        # The actuator's own losses, eq. (2): T_HSS = T_em - (c_r |w| + T_rf) sign(w). Together they
        # are the paper's "mechanical losses in the stages of the actuator and the gearbox"
        # (Conclusion); the power-flow efficiency eta^M (eq. 3) only scales the transmitted torque,
        # so the no-load drag of a back-driven 40:1 gearbox (seals, bearings, churning) shows here,
        # referred to the HSS. Bounds: T_rf up to about half the continuous torque
        # (K_e I_cont = 2.87 N*m: beyond it the drive could not move the rocker as both active
        # schemes do); c_r up to a loss of the continuous torque at ~100 rad/s.
        _plant(
            "hss_friction",
            "hss_friction_Nm",
            0.0,
            1.5,
            0.05,
            "Coulomb torque on the motor shaft: a loss of constant size reversing with omega_HSS, "
            "independent of i_q (unlike gearbox_efficiency); with the actuator back-driven "
            "(passive) a Coulomb drag on the rocker of G T_rf / eta at the LSS",
        ),
        _plant(
            "hss_damping",
            "hss_viscous_Nms_per_rad",
            0.0,
            0.03,
            0.001,
            "viscous torque on the motor shaft: a loss proportional to omega_HSS, independent of "
            "i_q; back-driven, a damper on the rocker of G^2 c_r / eta at the LSS",
        ),
        _plant(
            "shaft_stiffness",
            "lss_stiffness_Nm_per_rad",
            300.0,
            30000.0,
            300.0,
            "LSS twist: motor/rocker phase lag growing with frequency, LSS-angle residual in phase "
            "with the rocker torque",
        ),
        _plant(
            "sprung_mass",
            "sprung_mass_kg",
            200.0,
            500.0,
            10.0,
            "body-mode frequency and sprung acceleration amplitude scale as 1/sqrt(m_s), 1/m_s",
        ),
        _plant(
            "unsprung_mass",
            "unsprung_mass_kg",
            20.0,
            120.0,
            2.0,
            "wheel-hop frequency (~12 Hz) shifts: residual concentrated near wheel hop",
        ),
        _plant(
            "tyre_stiffness",
            "tyre_stiffness_N_per_m",
            1.0e5,
            8.0e5,
            1.0e4,
            "wheel-hop frequency and the road-to-deflection gain above the body mode",
        ),
        _plant(
            "torque_constant",
            "torque_constant_Nm_per_A",
            0.2,
            1.2,
            0.02,
            "actuator force proportional to the measured current: residual proportional to i_q in "
            "every channel",
        ),
    )
}

SENSOR_KINDS = ("sensor_delay", "sensor_gain", "sensor_offset")
_SENSOR_SIGNATURE = {
    "sensor_delay": "a pure time shift of one channel: "
    "residual ~ delay x derivative of the signal, cross-correlation with the signal peaking at "
    "the lag",
    "sensor_gain": "a scaled channel: residual proportional to the channel itself",
    "sensor_offset": "a constant residual in one channel (non-zero residual mean)",
}


def sensor_effect(kind: str, channel: str, channel_rms: float = 1.0) -> Effect:
    """A sensor effect on ``channel``; the offset's bounds/scale follow the channel's RMS."""
    if kind == "sensor_delay":
        par = EffectParameter(f"sensor.{channel}.delay_s", 0.0, 0.05, 0.002, 0.0)
    elif kind == "sensor_gain":
        par = EffectParameter(f"sensor.{channel}.gain", 0.5, 2.0, 0.02, 1.0)
    elif kind == "sensor_offset":
        r = max(float(channel_rms), 1e-12)
        par = EffectParameter(f"sensor.{channel}.offset", -2.0 * r, 2.0 * r, 0.05 * r, 0.0)
    else:
        raise KeyError(f"unknown sensor effect {kind!r}")
    return Effect(kind, SENSOR, (par,), _SENSOR_SIGNATURE[kind], channel)


#: Every candidate name ``--candidates`` accepts (a sensor kind means: every measured channel;
#: ``kind:signal`` selects one).
CANDIDATE_NAMES = tuple(PLANT_EFFECTS) + SENSOR_KINDS


@dataclass(frozen=True)
class Refined:
    """A declared value the refinement may move: within -``low`` .. +``band`` of it (relative;
    ``low`` None: +-``band``), with a Gaussian prior of relative standard deviation ``prior``
    about it."""

    name: str
    band: float
    prior: float
    low: float | None = None

    def bounds(self, declared: float) -> tuple[float, float]:
        """[lower, upper] about ``declared`` (SI)."""
        low = self.band if self.low is None else self.low
        lo, hi = declared * (1.0 - low), declared * (1.0 + self.band)
        return (lo, hi) if lo <= hi else (hi, lo)


#: Declared-model refinement, fitted before and with every candidate so that nominal mismatch
#: (a few % in masses, stiffnesses, damping, actuator constants) is not taken for an effect:
#: the paper's linearised strut (k_SD, c_SD of Table I) is its least certain figure (a wider band,
#: not so wide that c_SD could stand in for a Coulomb friction at one frequency); the masses,
#: tyre stiffness, torque constant and gearbox efficiency are known to a few %.
#: The last is the width of the gearbox's switching law, a model constant no data sheet gives:
#: the power flow over which its loss turns from motoring (eta) to generating (1/eta), eqs.
#: (3)-(4); wide (0.1-4 W), with a prior as wide as the declared value.
#: Never reported as a finding; written into the saved model. A candidate effect on one of these
#: parameters is an effect only outside its band (``drake_systems.identify``).
REFINEMENT = (
    Refined("strut_stiffness_N_per_m", 0.12, 0.05),
    Refined("strut_damping_Ns_per_m", 0.15, 0.05),
    Refined("sprung_mass_kg", 0.07, 0.03),
    Refined("unsprung_mass_kg", 0.08, 0.03),
    Refined("tyre_stiffness_N_per_m", 0.08, 0.03),
    Refined("torque_constant_Nm_per_A", 0.07, 0.03),
    Refined("gearbox_efficiency", 0.07, 0.03),
    Refined("power_flow_smoothing_W", 1.0, 1.0, low=0.95),
    Refined("model.linkage_curvature", 1.5, 1.0),
)
REFINED_NAMES = frozenset(r.name for r in REFINEMENT)


def resolve_candidates(
    names: Sequence[str] | None,
    channels: Sequence[str],
    channel_rms: dict[str, float] | None = None,
) -> list[Effect]:
    """Effects for ``--candidates`` (None: all), sensor kinds expanded over ``channels``.

    ``KeyError`` names an unknown candidate or channel.
    """
    channel_rms = channel_rms or {}
    selected = list(CANDIDATE_NAMES) if not names else [n.strip() for n in names if n.strip()]
    out: list[Effect] = []
    for item in selected:
        kind, _, channel = item.partition(":")
        if kind in PLANT_EFFECTS and not channel:
            out.append(PLANT_EFFECTS[kind])
        elif kind in SENSOR_KINDS:
            chans = [channel] if channel else list(channels)
            for c in chans:
                if c not in channels:
                    raise KeyError(
                        f"candidate {item!r}: {c!r} is not a measured channel "
                        f"(measured: {', '.join(channels)})"
                    )
                out.append(sensor_effect(kind, c, channel_rms.get(c, 1.0)))
        else:
            raise KeyError(
                f"unknown candidate effect {item!r} (choose from {', '.join(CANDIDATE_NAMES)})"
            )
    seen, unique = set(), []
    for e in out:
        if e.label not in seen:
            seen.add(e.label)
            unique.append(e)
    return unique
