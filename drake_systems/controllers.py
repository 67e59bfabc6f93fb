"""The torque and position schemes as Drake systems at the 200 Hz SYNC rate (Section IV, V).

Registers ``"torque"`` and ``"position"`` in :data:`drake_systems.diagram.SCHEMES` on import.

:class:`HinfSchemeSystem` is a Python LeafSystem that runs only at the control rate (one periodic
discrete update per SYNC; python-callback cost ~10-30 us per call is irrelevant at 200 Hz). Its
law is :class:`drake_systems.hinf.SchemeLaw`, the same numpy code the CAN controller node runs,
so simulation and bridge agree by construction.

Timing (CiA 301): at SYNC k (t = k/200 s, offset 0) the update samples
y = [suspension_deflection_m, sprung_acceleration_m_s2] and stores the command computed from it
in discrete state; the state output port holds it from t_k on. The scheme wiring connects that
port to the drive through ``SchemeHandles.connect_drive_command(port, latency_periods=1)`` (a
DiscreteTimeDelay of one period), so the command computed at SYNC k takes effect at SYNC k+1.
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from analysis.schema import CONTROL
from drake_systems import diagram, hinf
from drake_systems.drive import DRIVE_COMMAND_NAMES
from drake_systems.parameters import Parameters

MEASUREMENT_NAMES = ("suspension_deflection_m", "sprung_acceleration_m_s2")


class HinfSchemeSystem(LeafSystem):
    """Discrete H-inf scheme: input ``measurements`` [dl_s (m), zddot_s (m/s^2)]; state output
    ports ``drive_command`` (``DRIVE_COMMAND_NAMES``) and ``control`` (/control topic order)."""

    def __init__(self, law: hinf.SchemeLaw):
        super().__init__()
        self._law = law
        n = law.nstates
        self._measurements = self.DeclareVectorInputPort("measurements", BasicVector(len(MEASUREMENT_NAMES)))
        self._x_index = self.DeclareDiscreteState(n)
        # before the first SYNC the drive sees "no mode" -> torque mode, zero target (passive)
        self._command_index = self.DeclareDiscreteState(len(DRIVE_COMMAND_NAMES))
        self._control_index = self.DeclareDiscreteState(len(CONTROL.signals))
        self.DeclarePeriodicDiscreteUpdateEvent(period_sec=law.period_s, offset_sec=0.0, update=self._update)
        self.drive_command_port = self.DeclareStateOutputPort("drive_command", self._command_index)
        self.control_port = self.DeclareStateOutputPort("control", self._control_index)

    @property
    def measurements_port(self):
        return self._measurements

    @property
    def law(self) -> hinf.SchemeLaw:
        return self._law

    def _update(self, context, discrete_state):
        y = self._measurements.Eval(context)
        x = context.get_discrete_state(self._x_index).get_value()
        x_next, command, control = self._law.compute(x, y)
        discrete_state.set_value(self._x_index, x_next)
        discrete_state.set_value(self._command_index, command)
        discrete_state.set_value(self._control_index, control)


def _make_scheme(name: str):
    def wire(builder, handles: diagram.SchemeHandles, params: Parameters) -> None:
        law = hinf.SchemeLaw(name, params)
        system = builder.AddNamedSystem("scheme", HinfSchemeSystem(law))
        builder.Connect(handles.signal_port(MEASUREMENT_NAMES), system.measurements_port)
        handles.connect_drive_command(system.drive_command_port, latency_periods=1)
        handles.control_port = system.control_port
        handles.systems["scheme"] = system

    wire.__doc__ = f"The {name} scheme: H-inf at {Parameters().control_rate_hz:g} Hz, one SYNC of latency."
    return wire


diagram.SCHEMES.setdefault("torque", _make_scheme("torque"))
diagram.SCHEMES.setdefault("position", _make_scheme("position"))
