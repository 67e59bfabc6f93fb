"""RigStepper: the rig + shaft + drive + road Diagram advanced step by step from outside.

For the CAN bridge's drive node (and anything else that owns the command path itself): the
drive's command inputs (CiA 402 mode, target torque, target LSS angle) are a fixed input port
of the Diagram, set before each step, so there is no scheme inside; the equations and wiring
are exactly :func:`drake_systems.diagram.add_plant`'s.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from analysis.parameters import Parameters
from analysis.schema import MODE_TORQUE
from drake_systems.diagram import (
    DEFAULT_ACCURACY,
    DEFAULT_INTEGRATOR,
    DEFAULT_MAX_STEP_S,
    add_plant,
    set_equilibrium,
)


class RigStepper:
    """One Simulator of the plant; ``step`` advances it with a held drive command.

    ``road_spec`` is a :class:`analysis.roads.RoadSpec` (the road is built for
    ``duration_s``; beyond it the road holds still). ``step`` returns every bus signal (all
    schema signals of /rig/*, /actuator/* plus the kinematics extras) at the new time.
    ``plant_engine``: the Diagram's plant, "symbolic" (SymbolicVectorSystem) or "numba"
    (``compiled_plant``'s LeafSystem); :class:`drake_systems.compiled_stepper.CompiledRigStepper`
    is the same model with the whole period in compiled code (the drive node's default).
    """

    def __init__(
        self,
        params: Parameters,
        road_spec,
        duration_s: float = 600.0,
        integrator: str = DEFAULT_INTEGRATOR,
        accuracy: float = DEFAULT_ACCURACY,
        max_step_s: float = DEFAULT_MAX_STEP_S,
        road_port_factory=None,
        plant_engine: str = "symbolic",
    ):
        from pydrake.systems.analysis import ResetIntegratorFromFlags, Simulator
        from pydrake.systems.framework import DiagramBuilder

        self.params = params
        self.plant_engine = plant_engine
        builder = DiagramBuilder()
        if road_port_factory is not None:
            road_port = road_port_factory(builder)
        else:
            from drake_systems.road import add_road_source

            road_port = add_road_source(builder, road_spec, duration_s)
        self._systems, command_input, bus_port, self.bus_names = add_plant(
            builder, params, road_port, plant_engine=plant_engine
        )
        self._command_port_index = builder.ExportInput(command_input, "drive_command")
        builder.ExportOutput(bus_port, "bus")
        self.diagram = builder.Build()
        self.diagram.set_name("pals rig stepper")
        self._sim = Simulator(self.diagram)
        integ = ResetIntegratorFromFlags(self._sim, integrator, max_step_s)
        if integrator != "runge_kutta2":
            integ.set_target_accuracy(accuracy)
        self._bus = self.diagram.get_output_port(0)
        self._command = self.diagram.get_input_port(0)
        self.reset()

    @property
    def time_s(self) -> float:
        return self._sim.get_context().get_time()

    def reset(self) -> None:
        """Back to t = 0 at static equilibrium, passive command (torque mode, zero target)."""
        ctx = self._sim.get_mutable_context()
        ctx.SetTime(0.0)
        set_equilibrium(self.diagram, self._systems, self.params, ctx)
        # one fixed value, updated in place each step (FixValue allocates a new one)
        self._fixed = self._command.FixValue(ctx, np.array([MODE_TORQUE, 0.0, 0.0]))
        self._command_value = np.zeros(3)
        self._sim.Initialize()

    def signals(self) -> dict[str, float]:
        values = self._bus.Eval(self._sim.get_context())
        return dict(zip(self.bus_names, values.tolist()))

    def step(
        self, dt_s: float, mode: float, target_torque_Nm: float, target_lss_angle_rad: float
    ) -> dict[str, Any]:
        """Hold the command for ``dt_s`` seconds; signals at the new time (bus names -> float)."""
        if not dt_s > 0.0:
            raise ValueError(f"dt_s must be > 0, got {dt_s!r}")
        ctx = self._sim.get_mutable_context()
        cmd = self._command_value
        cmd[0], cmd[1], cmd[2] = mode, target_torque_Nm, target_lss_angle_rad
        self._fixed.GetMutableData().get_mutable_value().SetFromVector(cmd)  # notifies dependents
        self._sim.AdvanceTo(ctx.get_time() + dt_s)
        return self.signals()
