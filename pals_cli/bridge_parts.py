"""The parts ``pals bridge`` hands its nodes: the drive node's plant, the controller node's law.

can_bridge knows the protocols (``Plant``, ``ControlLaw``) and the protocol-test parts; the rig
model and the H-inf law live in drake_systems, so they are composed here, imported only when
asked for (``pals bridge log`` and the inertia plant run without pydrake).
"""

from __future__ import annotations

import logging

from analysis.errors import ConfigError
from analysis.parameters import Parameters
from analysis.roads import parse_road
from can_bridge.run import LAWS, PLANTS, RunConfig, protocol_law, protocol_plant

log = logging.getLogger(__name__)

#: ``--engine`` of the rig plant: "compiled" (drake_systems.compiled_stepper: the Drake model's
#: Expressions compiled with numba, a whole SYNC period per call), "symbolic" / "numba" (Drake's
#: Simulator with the SymbolicVectorSystem / the numba LeafSystem plant: drake_systems.stepper)
PLANT_ENGINES = ("compiled", "symbolic", "numba")


def _parameters(values: dict) -> Parameters:
    try:
        return Parameters().with_overrides(values)
    except (KeyError, ValueError) as exc:
        raise ConfigError(str(exc.args[0] if exc.args else exc)) from None


def make_plant(
    kind: str,
    road: str = "harmonic",
    overrides: dict | None = None,
    seed: int = 0,
    engine: str | None = None,
):
    """The plant behind the drive node: ``rig`` (Drake model, needs pydrake) or ``inertia``.

    ``engine`` (rig only, :data:`PLANT_ENGINES`): None is "compiled" when it builds here, else
    "symbolic" with one warning (numba missing, an unwritable cache directory); an explicit
    engine that cannot be built is an error. The plant's ``plant_engine`` says which one runs.
    """
    if kind != "rig":
        return protocol_plant(RunConfig(plant=kind), overrides or {})
    if engine is not None and engine not in PLANT_ENGINES:
        raise ConfigError(f"unknown plant engine {engine!r} (choose {', '.join(PLANT_ENGINES)})")
    spec = parse_road(road, seed=seed)
    params = _parameters(overrides or {})
    try:
        from drake_systems.stepper import RigStepper
    except ImportError as exc:
        raise ConfigError(
            f"--plant rig needs the Drake rig stepper (drake_systems.stepper): {exc}"
        ) from None
    if engine in (None, "compiled"):
        try:
            from drake_systems.compiled_stepper import CompiledRigStepper

            return CompiledRigStepper(params, spec)
        except Exception as exc:  # noqa: BLE001 (numba import/compile/cache errors of any kind)
            if engine == "compiled":
                raise ConfigError(
                    f"the compiled plant engine cannot be built here: {exc}"
                ) from None
            log.warning(
                "compiled plant engine unavailable (%s); using Drake's Simulator with the "
                "symbolic plant",
                exc,
            )
            engine = "symbolic"
    return RigStepper(params, spec, plant_engine=engine)


def make_law(
    scheme: str, kind: str = "hinf", rate_hz: float = 200.0, overrides: dict | None = None
):
    """The control law of the controller node for ``scheme`` (torque | position)."""
    cfg = RunConfig(scheme=scheme, law=kind, rate_hz=rate_hz)
    if kind != "hinf" or scheme not in ("torque", "position"):
        return protocol_law(cfg, overrides or {})
    from can_bridge.controller_node import HinfLaw
    from drake_systems.hinf_law import SchemeController  # numpy/scipy/control, no pydrake

    params = _parameters({**(overrides or {}), "control_rate_hz": float(rate_hz)})
    return HinfLaw(scheme, SchemeController(scheme, params))


def plant_for_run(cfg: RunConfig, overrides: dict):
    """:data:`can_bridge.run.PlantFactory` of ``pals bridge run``."""
    return make_plant(cfg.plant, cfg.road, overrides, cfg.seed, cfg.engine)


def law_for_run(cfg: RunConfig, overrides: dict):
    """:data:`can_bridge.run.LawFactory` of ``pals bridge run``."""
    return make_law(cfg.scheme, cfg.law, cfg.rate_hz, overrides)


__all__ = [
    "LAWS",
    "PLANTS",
    "PLANT_ENGINES",
    "law_for_run",
    "make_law",
    "make_plant",
    "plant_for_run",
]
