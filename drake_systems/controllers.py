"""The torque and position schemes as Drake systems at the 200 Hz SYNC rate (Section IV, V).

Registers ``"torque"`` and ``"position"`` in :data:`drake_systems.diagram.SCHEMES` on import
(:func:`drake_systems.diagram.load_schemes` does it). :class:`HinfSchemeSystem` is a Python
LeafSystem that runs only at the control rate (one periodic discrete update per SYNC); its law is
:class:`drake_systems.hinf_law.SchemeLaw`, the numpy code the CAN controller node runs too.

Timing (CiA 301): at SYNC k (t = k/200 s) the update samples y = [suspension_deflection_m,
sprung_acceleration_m_s2] and stores the command computed from it in discrete state, wired to
the drive through ``SchemeHandles.connect_drive_command(port, latency_periods=1)`` (a
ZeroOrderHold at the SYNC instants): the command computed at SYNC k acts from SYNC k+1. With
``interpolate_position=True`` (position scheme) the drive target ramps linearly over each SYNC
period, as a CiA 402 drive in cyclic synchronous position mode does (built from C++ primitives
without drift); why, and what the staircase costs: docs/control.md, "Schemes".
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from analysis.parameters import Parameters
from analysis.schema import CONTROL
from drake_systems import diagram, hinf_law
from drake_systems.drive import DRIVE_COMMAND_NAMES

MEASUREMENT_NAMES = ("suspension_deflection_m", "sprung_acceleration_m_s2")


class HinfSchemeSystem(LeafSystem):
    """Discrete H-inf scheme: input ``measurements`` [dl_s (m), zddot_s (m/s^2)]; state output
    ports ``drive_command`` (``DRIVE_COMMAND_NAMES``) and ``control`` (/control topic order)."""

    def __init__(self, law: hinf_law.SchemeLaw):
        super().__init__()
        self._law = law
        n = law.nstates
        self._measurements = self.DeclareVectorInputPort(
            "measurements", BasicVector(len(MEASUREMENT_NAMES))
        )
        self._x_index = self.DeclareDiscreteState(n)
        # before the first SYNC the drive sees "no mode" -> torque mode, zero target (passive)
        self._command_index = self.DeclareDiscreteState(len(DRIVE_COMMAND_NAMES))
        self._control_index = self.DeclareDiscreteState(len(CONTROL.signals))
        # [previous target angle c_{k-1} (rad), rate (c_k - c_{k-1})/T (rad/s)] for the CSP ramp
        self._ramp_index = self.DeclareDiscreteState(2)
        self.DeclarePeriodicDiscreteUpdateEvent(
            period_sec=law.period_s, offset_sec=0.0, update=self._update
        )
        self.drive_command_port = self.DeclareStateOutputPort("drive_command", self._command_index)
        self.control_port = self.DeclareStateOutputPort("control", self._control_index)
        self.target_ramp_port = self.DeclareStateOutputPort("target_ramp", self._ramp_index)

    @property
    def measurements_port(self):
        return self._measurements

    @property
    def law(self) -> hinf_law.SchemeLaw:
        return self._law

    def _update(self, context, discrete_state):
        y = self._measurements.Eval(context)
        x = context.get_discrete_state(self._x_index).get_value()
        x_next, command, control = self._law.compute(x, y)
        previous = context.get_discrete_state(self._command_index).get_value()[2]
        discrete_state.set_value(
            self._ramp_index, [previous, (command[2] - previous) / self._law.period_s]
        )
        discrete_state.set_value(self._x_index, x_next)
        discrete_state.set_value(self._command_index, command)
        discrete_state.set_value(self._control_index, control)


def connect_interpolated_command(
    builder, handles: diagram.SchemeHandles, system: HinfSchemeSystem
) -> None:
    """One SYNC of latency (ZeroOrderHold "command_latency", as ``connect_drive_command``) and the
    CSP linear interpolation of the target angle (module docstring)."""
    from pydrake.systems.primitives import Integrator, MatrixGain, Multiplexer, ZeroOrderHold

    period = handles.control_period_s
    hold = builder.AddNamedSystem("command_latency", ZeroOrderHold(period, 3))
    builder.Connect(system.drive_command_port, hold.get_input_port())
    ramp_hold = builder.AddNamedSystem("target_ramp_latency", ZeroOrderHold(period, 2))
    builder.Connect(system.target_ramp_port, ramp_hold.get_input_port())
    ramp = builder.AddNamedSystem("target_ramp", Integrator(1))  # s' = held rate
    rate = builder.AddSystem(MatrixGain(np.array([[0.0, 1.0]])))
    builder.Connect(ramp_hold.get_output_port(), rate.get_input_port())
    builder.Connect(rate.get_output_port(), ramp.get_input_port())
    anchor = builder.AddNamedSystem("target_ramp_anchor", ZeroOrderHold(period, 1))  # s(t_SYNC)
    builder.Connect(ramp.get_output_port(), anchor.get_input_port())
    mux = builder.AddSystem(Multiplexer([3, 2, 1, 1]))
    for i, port in enumerate(
        (
            hold.get_output_port(),
            ramp_hold.get_output_port(),
            ramp.get_output_port(),
            anchor.get_output_port(),
        )
    ):
        builder.Connect(port, mux.get_input_port(i))
    # [mode, torque, angle, c_prev, rate, s, s_anchor] -> [mode, torque, c_prev + s - s_anchor]
    select = np.zeros((3, 7))
    select[0, 0] = select[1, 1] = 1.0
    select[2, 3], select[2, 5], select[2, 6] = 1.0, 1.0, -1.0
    command = builder.AddNamedSystem("csp_interpolation", MatrixGain(select))
    builder.Connect(mux.get_output_port(0), command.get_input_port())
    handles.connect_drive_command(command.get_output_port(), latency_periods=0)


def _make_scheme(name: str, interpolate_position: bool = True):
    def wire(builder, handles: diagram.SchemeHandles, params: Parameters) -> None:
        law = hinf_law.SchemeLaw(name, params)
        system = builder.AddNamedSystem("scheme", HinfSchemeSystem(law))
        builder.Connect(handles.signal_port(MEASUREMENT_NAMES), system.measurements_port)
        if name == "position" and interpolate_position:
            connect_interpolated_command(builder, handles, system)
        else:
            handles.connect_drive_command(system.drive_command_port, latency_periods=1)
        handles.control_port = system.control_port
        handles.systems["scheme"] = system

    wire.__doc__ = (
        f"The {name} scheme: H-inf at {Parameters().control_rate_hz:g} Hz, one SYNC of latency."
    )
    return wire


diagram.SCHEMES.setdefault("torque", _make_scheme("torque"))
diagram.SCHEMES.setdefault("position", _make_scheme("position"))
