"""The rig Diagram: road -> rig <-> shaft <-> drive <- scheme, logged per schema topic.

:func:`build_diagram` wires C++-evaluated systems only (SymbolicVectorSystems, primitives);
Python runs only in a scheme's discrete controller (at 200 Hz) and between ``AdvanceTo`` slices.
Its loop structure (no algebraic loops) and the plant engines: :func:`build_diagram`.

Every logged/measured signal is one element of a named "bus" vector (``bus_names()``). One
VectorLogSink logs the raw states and inputs (``RAW_NAMES``) and ``BuiltDiagram.loggers[topic]``
is a :class:`TopicLog` view whose rows are that topic's ``signal_names`` in schema order, computed
after the run by the same equations in numpy (:func:`raw_to_bus`; a test holds them to the C++
bus). Schemes read measured signals from the C++ bus (:meth:`SchemeHandles.signal_port`) and
command the drive through :meth:`SchemeHandles.connect_drive_command`, which inserts the CiA 301
one-SYNC latency. The schemes: :data:`SCHEMES` and :func:`load_schemes`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from analysis.parameters import Parameters
from analysis.schema import MODE_TORQUE, TOPICS_BY_NAME
from drake_systems.drive import DRIVE_COMMAND_NAMES, DRIVE_OUTPUTS, DRIVE_STATE_NAMES
from drake_systems.rig import KINEMATICS_OUTPUTS, RIG_SIGNALS_OUTPUTS, RIG_STATE_NAMES
from drake_systems.shaft import SHAFT_OUTPUTS, SHAFT_STATE_NAMES

log = logging.getLogger(__name__)

ROAD_NAMES = ("road_position_m", "road_velocity_m_s")
#: Topics the simulation logs (the CAN-only topics are the bridge's; /control only if the scheme
#: provides it).
SIMULATED_TOPICS = (
    "/rig/body",
    "/rig/wheel",
    "/rig/suspension",
    "/rig/road",
    "/actuator/shaft",
    "/actuator/drive",
)

#: Integrator names accepted by :func:`simulate` (Drake's ResetIntegratorFromFlags names).
INTEGRATORS = (
    "runge_kutta3",
    "bogacki_shampine3",
    "runge_kutta5",
    "runge_kutta2",
    "radau3",
    "implicit_euler",
)
ERROR_CONTROLLED = frozenset(INTEGRATORS) - {"runge_kutta2"}
# Chosen by measurement (2 Hz harmonic, 4 s, RMS of every logged signal vs a 1e-7 run): RK3 at
# 1e-3 keeps continuous signals within 1.3e-4 relative; Bogacki-Shampine 3 and RK5 at the same
# tolerance are slower and less accurate here, fixed-step RK2 at 0.5 ms is ~45 % faster but
# 1.6e-3 off on the rocker torque (backlash impacts), implicit Radau3 is ~100x slower (the
# backlash/clamp switches defeat its Newton iterations). The drive's fast poles (-3142 1/s
# i_q* filter, -2588 +- 870j 1/s current loop) keep explicit steps below ~0.8 ms.
DEFAULT_INTEGRATOR = "runge_kutta3"
DEFAULT_ACCURACY = 1e-3
DEFAULT_MAX_STEP_S = 2e-3


@dataclass
class SchemeHandles:
    """What a scheme needs to wire itself in (passed to each ``SCHEMES`` entry)."""

    builder: Any
    params: Parameters
    #: InputPort (size 3: ``DRIVE_COMMAND_NAMES`` = mode, target torque [N*m at the motor shaft],
    #: target LSS angle [rad from equilibrium]); connect via :meth:`connect_drive_command`.
    drive_command_input: Any
    #: The bus OutputPort (``bus_names``); None until :meth:`signal_port` first needs it (a
    #: Diagram whose scheme reads no signal gets no bus systems: see :func:`add_bus`).
    bus_port: Any
    bus_names: tuple[str, ...]
    control_period_s: float
    #: Set by the scheme: an OutputPort with the /control topic's signals (schema order), if any.
    control_port: Any = None
    systems: dict[str, Any] = field(default_factory=dict)
    #: Adds the bus and returns its port (used when ``bus_port`` is None).
    bus_factory: Callable[[], Any] | None = None

    def signal_port(self, names: Sequence[str]):
        """OutputPort carrying ``names`` (schema signal names on the bus) in that order.

        Adds a C++ MatrixGain row selection of the bus. Available: every signal of the simulated
        topics (e.g. ``analysis.schema.CAN_MEASURED``).
        """
        from pydrake.systems.primitives import MatrixGain

        sel = _selection(self.bus_names, names)
        if self.bus_port is None:
            self.bus_port = self.bus_factory()
        gain = self.builder.AddSystem(MatrixGain(sel))
        self.builder.Connect(self.bus_port, gain.get_input_port())
        return gain.get_output_port()

    def connect_drive_command(self, port, latency_periods: int = 1) -> None:
        """Drive the drive's command input from ``port`` (size 3) through ``latency_periods`` SYNCs.

        With a controller whose output is updated at each SYNC from the samples of that SYNC,
        ``latency_periods=1`` (CiA 301: an RPDO received between SYNC k-1 and k takes effect at
        SYNC k) delays it by one control period; the hold's initial output is zeros, which the
        drive reads as "no mode": torque mode with zero target (passive) until the first command.
        ``latency_periods=0`` connects directly (a continuous or constant command).
        """
        from pydrake.systems.primitives import DiscreteTimeDelay, ZeroOrderHold

        if latency_periods <= 0:
            self.builder.Connect(port, self.drive_command_input)
            return
        # A ZeroOrderHold at the SYNC instants samples the controller's output *before* that
        # SYNC's own update (simultaneous discrete updates read pre-update values): the command
        # computed at SYNC k-1 is applied during [SYNC k, SYNC k+1): one period. Each further
        # period is one DiscreteTimeDelay step.
        n = len(DRIVE_COMMAND_NAMES)
        hold = self.builder.AddNamedSystem(
            "command_latency", ZeroOrderHold(self.control_period_s, n)
        )
        self.builder.Connect(port, hold.get_input_port())
        out = hold.get_output_port()
        if latency_periods > 1:
            delay = self.builder.AddNamedSystem(
                "command_latency_extra",
                DiscreteTimeDelay(self.control_period_s, int(latency_periods) - 1, n),
            )
            self.builder.Connect(out, delay.get_input_port())
            out = delay.get_output_port()
        self.builder.Connect(out, self.drive_command_input)


def _selection(bus_names: Sequence[str], names: Sequence[str]) -> np.ndarray:
    index = {n: i for i, n in enumerate(bus_names)}
    missing = [n for n in names if n not in index]
    if missing:
        raise KeyError(f"signals not on the bus: {missing}")
    sel = np.zeros((len(names), len(bus_names)))
    for row, n in enumerate(names):
        sel[row, index[n]] = 1.0
    return sel


#: The passive scheme's drive command [mode, target torque, target LSS angle].
PASSIVE_COMMAND = (float(MODE_TORQUE), 0.0, 0.0)


def _passive_scheme(builder, handles: SchemeHandles, params: Parameters) -> None:
    """The paper's "passive": drive in torque mode with zero target torque.

    (:func:`build_diagram` compiles this constant command into the plant instead of wiring this
    scheme; it is what a caller passing it as ``scheme_factory`` gets.)"""
    from pydrake.systems.primitives import ConstantVectorSource

    source = builder.AddNamedSystem("scheme", ConstantVectorSource(list(PASSIVE_COMMAND)))
    handles.connect_drive_command(source.get_output_port(), latency_periods=0)


SchemeFn = Callable[[Any, SchemeHandles, Parameters], None]


#: name -> callable(builder, handles, params). "passive" is defined here; the H-inf schemes add
#: themselves when drake_systems.controllers is imported (python-control, ~2 s, so not at this
#: module's import): :func:`load_schemes` gives the whole registry.
SCHEMES: dict[str, SchemeFn] = {"passive": _passive_scheme}


def load_schemes() -> dict[str, SchemeFn]:
    """:data:`SCHEMES` after importing the modules that register schemes (torque, position)."""
    try:
        from drake_systems import controllers  # noqa: F401  (registers itself via setdefault)
    except ImportError as exc:
        log.debug("no controllers module: %s", exc)
    return SCHEMES


class _RowsLog:
    """Rows of a VectorLog (same read API: sample_times(), data() [n x N], num_samples())."""

    def __init__(self, log, rows, bus_of=None):
        self._log, self._rows, self._bus_of = log, rows, bus_of

    def sample_times(self):
        return self._log.sample_times()

    def data(self):
        data = self._log.data() if self._bus_of is None else self._bus_of(self._log)
        return data[self._rows, :]

    def num_samples(self):
        return self._log.num_samples()


class _SelectedLog:
    """Rows ``select`` of a VectorLog (sample_times(), data())."""

    def __init__(self, log, select):
        self._log, self._select = log, select

    def sample_times(self):
        return self._log.sample_times()

    def data(self):
        return np.asarray(self._log.data())[self._select, :]


class _RawBus:
    """The bus signals of a raw log (``RAW_NAMES`` rows), computed once per log content (the six
    topic views share it; a cleared and re-run log is recomputed: the key hashes the data)."""

    def __init__(self, params: Parameters):
        self.params = params
        self._key, self._bus = None, None

    def __call__(self, log) -> np.ndarray:
        import hashlib

        raw = np.ascontiguousarray(log.data(), dtype=float)
        key = (raw.shape, hashlib.blake2b(raw.tobytes(), digest_size=16).digest())
        if key != self._key:
            self._bus = (
                raw_to_bus(self.params, raw) if raw.shape[1] else np.zeros((len(bus_names()), 0))
            )
            self._key = key
        return self._bus


class TopicLog:
    """One topic's view of the logger, used like a VectorLogSink: ``FindLog(context)``
    returns a log whose ``data()`` rows are exactly the topic's ``signal_names`` (schema order);
    ``FindMutableLog(context)`` is the shared log (``Clear()`` clears every topic).

    ``rows`` index ``bus_names``. The sink logs either the bus itself or (``bus_of``, what
    :func:`build_diagram` does) the raw states and inputs, from which ``bus_of`` computes the bus
    rows after the run with the same equations in numpy: per 1 ms sample that saves the C++
    evaluation of every derived signal (~10 us, ~15 % of a passive run).
    """

    def __init__(self, sink, rows: Sequence[int], topic: str, bus_of: Callable | None = None):
        self.sink, self.rows, self.topic, self._bus_of = sink, list(rows), topic, bus_of

    @property
    def size(self) -> int:
        return len(self.rows)

    def FindLog(self, context):  # noqa: N802 (Drake's spelling)
        return _RowsLog(self.sink.FindLog(context), self.rows, self._bus_of)

    def FindMutableLog(self, context):  # noqa: N802
        return self.sink.FindMutableLog(context)


@dataclass
class BuiltDiagram:
    diagram: Any
    loggers: dict[
        str, Any
    ]  #: topic name -> TopicLog (or VectorLogSink for /control): rows = topic.signal_names
    systems: dict[str, Any]  #: "plant", "kinematics", "road", "scheme", ... (named subsystems)
    params: Parameters
    scheme: str
    bus_names: tuple[str, ...]
    duration_s: float
    log_period_s: float = 1e-3
    #: The plant engine the Diagram was built with ("symbolic" or "numba"), for the metadata.
    plant_engine: str = "symbolic"

    def initial_state(self, context) -> None:
        """Static equilibrium (rig), key centred in the gap (shaft), drive at rest."""
        set_equilibrium(self.diagram, self.systems, self.params, context)


def set_equilibrium(diagram, systems, params: Parameters, context) -> None:
    """The plant's state at static equilibrium (rig), key centred in the gap (shaft), drive at
    rest."""
    from drake_systems.dynamics import plant_model

    plant_ctx = diagram.GetMutableSubsystemContext(systems["plant"], context)
    plant_ctx.SetContinuousState(plant_model(params).equilibrium_state())


def bus_names() -> tuple[str, ...]:
    """Names of the bus elements, in order (every schema signal of the plant once, plus extras)."""
    names = (
        RIG_SIGNALS_OUTPUTS
        + ROAD_NAMES
        + DRIVE_OUTPUTS
        + SHAFT_OUTPUTS
        + KINEMATICS_OUTPUTS
        + DRIVE_COMMAND_NAMES
        + ("drive_rocker_torque_input_Nm",)
    )
    assert len(set(names)) == len(names), "bus signal names must be unique"
    return names


#: The raw vector the Diagram logs (the plant's state and its road and command inputs): every
#: bus signal is a function of it (:func:`raw_to_bus`). Logging it evaluates nothing but copies.
RAW_NAMES = (
    RIG_STATE_NAMES + SHAFT_STATE_NAMES + DRIVE_STATE_NAMES + ROAD_NAMES + DRIVE_COMMAND_NAMES
)


#: ``plant_engine`` values of :func:`build_diagram` (``drake_systems.compiled_plant``).
PLANT_ENGINES = ("symbolic", "numba")
DEFAULT_PLANT_ENGINE = "symbolic"
#: What ``build_diagram(plant_engine=None)`` uses for the passive scheme (its command compiled in).
PASSIVE_PLANT_ENGINE = "numba"


def _numba_or_symbolic(params: Parameters, command) -> str:
    """ "numba" if the compiled plant builds here, else "symbolic" with one warning: a default
    must not stop a simulation that the symbolic plant can run (numba missing, a read-only cache
    directory, a numba that cannot compile). An explicit ``plant_engine="numba"`` still fails."""
    try:
        from drake_systems.compiled_plant import compiled_plant

        compiled_plant(params, None if command is None else tuple(float(c) for c in command))
    except Exception as exc:  # noqa: BLE001 - any failure of the optional engine means: fall back
        log.warning(
            "numba plant unavailable (%s: %s): using the symbolic plant", type(exc).__name__, exc
        )
        return "symbolic"
    return "numba"


def add_plant_core(
    builder,
    params: Parameters,
    road_port,
    command: Sequence[float] | None = None,
    plant_engine: str = "symbolic",
) -> dict[str, Any]:
    """Add the plant (rig + shaft + drive) and its kinematics, wired: what every derivative
    evaluation needs (:func:`drake_systems.dynamics.make_plant_systems`).

    Returns "systems" ("plant", "kinematics", "kinematics_inputs"), "command_input" (the drive's
    command InputPort, ``DRIVE_COMMAND_NAMES``: input 2 of the "kinematics_inputs" Multiplexer,
    whose output [plant output, road, command] the kinematics AffineSystem maps to the plant's
    input and the log records; with a constant ``command`` compiled into the plant, as
    :func:`build_diagram` does for the passive scheme, the port only feeds the log), "command"
    (that constant or None), "road" (the road port), "kinematics_input" (the Multiplexer's
    output), "plant_input" (the kinematics output, ``dynamics.plant_system_input_names``) and
    "plant_output" (the plant's output: its state ``dynamics.PLANT_STATE_NAMES``, then the
    kinematics powers).

    ``plant_engine`` "numba": the plant is ``compiled_plant.make_compiled_plant`` (the same
    Expressions compiled, the kinematics folded in: its inputs are the road and, without a
    constant command, the command, connected directly); the "kinematics" AffineSystem is then
    outside the loop and only feeds "plant_input" (the bus, when a scheme reads it).
    """
    from pydrake.systems.primitives import Multiplexer

    from drake_systems.dynamics import PLANT_INPUT_NAMES, make_plant_systems

    if plant_engine not in PLANT_ENGINES:
        raise ValueError(
            f"unknown plant engine {plant_engine!r} (choose {', '.join(PLANT_ENGINES)})"
        )
    plant_sys, kin_sys = make_plant_systems(params, command)
    if plant_engine == "numba":
        from drake_systems.compiled_plant import make_compiled_plant

        plant_sys = make_compiled_plant(params, command)
    plant = builder.AddNamedSystem("plant", plant_sys)
    kin = builder.AddNamedSystem("kinematics", kin_sys)
    assert PLANT_INPUT_NAMES == ROAD_NAMES + DRIVE_COMMAND_NAMES
    kin_in = builder.AddNamedSystem(
        "kinematics_inputs",
        Multiplexer([plant.get_output_port().size(), len(ROAD_NAMES), len(DRIVE_COMMAND_NAMES)]),
    )
    builder.Connect(plant.get_output_port(), kin_in.get_input_port(0))
    builder.Connect(road_port, kin_in.get_input_port(1))
    builder.Connect(kin_in.get_output_port(0), kin.get_input_port())
    if plant_engine == "numba":
        builder.Connect(road_port, plant.get_input_port(0))
        if command is None:
            # one InputPort for the caller (a scheme connects, the stepper exports it) feeding both
            # the plant and the log's Multiplexer
            from pydrake.systems.primitives import PassThrough

            fan = builder.AddNamedSystem("command_input", PassThrough(len(DRIVE_COMMAND_NAMES)))
            builder.Connect(fan.get_output_port(), kin_in.get_input_port(2))
            builder.Connect(fan.get_output_port(), plant.get_input_port(1))
            command_input = fan.get_input_port()
        else:
            command_input = kin_in.get_input_port(2)
    else:
        builder.Connect(kin.get_output_port(), plant.get_input_port())
        command_input = kin_in.get_input_port(2)
    systems = {"plant": plant, "kinematics": kin, "kinematics_inputs": kin_in}
    return {
        "systems": systems,
        "command_input": command_input,
        "command": None if command is None else tuple(float(c) for c in command),
        "road": road_port,
        "kinematics_input": kin_in.get_output_port(0),
        "plant_input": kin.get_output_port(),
        "plant_output": plant.get_output_port(),
    }


def add_bus(builder, params: Parameters, core: dict[str, Any]):
    """Add the stateless "plant_signals" system computing ``bus_names()`` from the plant's state
    and inputs; returns the bus OutputPort (adds "plant_signals" and its input Multiplexer to
    ``core["systems"]``).

    The bus is evaluated only when something reads it (a scheme's 200 Hz sample, the stepper),
    but a stateless SymbolicVectorSystem carries a dummy continuous state
    (``symbolic_ops.stateless_system``) whose derivative Drake evaluates with every step stage
    (an Environment copy of its ~24 variables, ~1.5 us), so a Diagram that reads no bus signal
    (passive) does not get one.
    """
    from pydrake.systems.primitives import Demultiplexer, Multiplexer

    from drake_systems.dynamics import (
        PLANT_STATE_NAMES,
        make_kinematics_outputs_system,
        make_plant_signals_system,
    )

    systems = core["systems"]
    n_x = len(PLANT_STATE_NAMES)
    n_out = core["plant_output"].size()
    state = builder.AddNamedSystem("plant_state", Demultiplexer([n_x, n_out - n_x]))
    builder.Connect(core["plant_output"], state.get_input_port())
    kin = builder.AddNamedSystem("kinematics_outputs", make_kinematics_outputs_system(params))
    builder.Connect(core["plant_output"], kin.get_input_port())
    n_in = core["plant_input"].size()
    sig_in = builder.AddNamedSystem(
        "plant_signals_inputs", Multiplexer([n_x, n_in, len(ROAD_NAMES), len(KINEMATICS_OUTPUTS)])
    )
    builder.Connect(state.get_output_port(0), sig_in.get_input_port(0))
    builder.Connect(core["plant_input"], sig_in.get_input_port(1))
    builder.Connect(core["road"], sig_in.get_input_port(2))
    builder.Connect(kin.get_output_port(), sig_in.get_input_port(3))
    names = list(bus_names())
    names[names.index("drive_rocker_torque_input_Nm")] = "rocker_torque_Nm"
    signals = builder.AddNamedSystem(
        "plant_signals", make_plant_signals_system(params, names, core.get("command"))
    )
    builder.Connect(sig_in.get_output_port(0), signals.get_input_port())
    systems.update(
        plant_state=state,
        kinematics_outputs=kin,
        plant_signals_inputs=sig_in,
        plant_signals=signals,
    )
    return signals.get_output_port()


def add_plant(builder, params: Parameters, road_port, plant_engine: str = "symbolic"):
    """Add the plant, its kinematics and the bus (``plant_signals``).

    Returns (systems, command_input, bus_port, bus_names); ``command_input`` is the drive's
    command InputPort (``DRIVE_COMMAND_NAMES``). ``plant_engine``: as :func:`add_plant_core`.
    """
    core = add_plant_core(builder, params, road_port, plant_engine=plant_engine)
    bus_port = add_bus(builder, params, core)
    return core["systems"], core["command_input"], bus_port, bus_names()


def raw_to_bus(params: Parameters, raw: np.ndarray) -> np.ndarray:
    """Every bus signal (``bus_names()`` order, rows) from raw samples (``RAW_NAMES`` rows, N
    columns).

    The plant's own equations with numpy, vectorized over the samples
    (:class:`drake_systems.dynamics.PlantModel`: the same functions as the Drake systems, the same
    polynomial kinematics; tests check that they agree with the Drake bus to 1e-9).
    """
    from drake_systems.dynamics import plant_model

    raw = np.asarray(raw, dtype=float)
    n_x = len(RIG_STATE_NAMES) + len(SHAFT_STATE_NAMES) + len(DRIVE_STATE_NAMES)
    x, inputs = raw[:n_x], raw[n_x:]
    model = plant_model(params)
    with np.errstate(all="ignore"):  # where() evaluates both branches
        pw = model.rig.powers(x[1])
        kin = model.rig.kinematics_outputs(x[1], powers=pw)
        ev = model.evaluate(
            list(x),
            list(inputs),
            kin=kin,
            coef=model.coefficients(list(x), list(inputs[:2]), powers=pw),
        )
    ev.update(zip(KINEMATICS_OUTPUTS, kin))
    ev["drive_rocker_torque_input_Nm"] = ev["rocker_torque_Nm"]
    n = raw.shape[1] if raw.ndim == 2 else 1
    return np.vstack(
        [np.broadcast_to(np.asarray(ev[name], dtype=float), (n,)) for name in bus_names()]
    )


def build_diagram(
    params: Parameters,
    road_spec,
    scheme: str = "passive",
    duration_s: float = 10.0,
    log_period_s: float = 1e-3,
    scheme_factory: SchemeFn | None = None,
    road_port_factory: Callable[[Any], Any] | None = None,
    plant_engine: str | None = None,
) -> BuiltDiagram:
    """Build the full rig Diagram.

    ``road_spec`` is a :class:`analysis.roads.RoadSpec` (its source is built for
    ``duration_s``); ``road_port_factory(builder) -> OutputPort [z_r, zdot_r]`` replaces it (tests).
    ``scheme_factory`` overrides ``SCHEMES[scheme]``. Loggers publish every ``log_period_s``.
    ``plant_engine``: "symbolic" (the plant SymbolicVectorSystem) or "numba" (the same
    Expressions compiled, :mod:`drake_systems.compiled_plant`; :func:`add_plant_core`); None:
    ``PASSIVE_PLANT_ENGINE`` for the passive scheme, else ``DEFAULT_PLANT_ENGINE``.

    Loop structure (no algebraic loops): the continuous plant is one SymbolicVectorSystem
    ("plant": rig, shaft and drive, :func:`drake_systems.dynamics.make_plant_systems`) whose
    output is its state and the kinematics powers (no feedthrough); the "kinematics_inputs"
    Multiplexer adds the road and the drive command, and the "kinematics" AffineSystem turns
    that into the plant's input (the command, the rig's theta-only acceleration coefficients,
    three affine features); the log records the Multiplexer's output. With ``"numba"`` "plant"
    is the same Expressions compiled (a Python LeafSystem with the kinematics folded in, reading
    the road and command directly; "kinematics" then only feeds the bus): faster for the
    passive scheme, equally fast for the torque and position schemes, whose Python controllers
    dominate (docs/performance.md), so they keep the SymbolicVectorSystem. Signals that depend
    on inputs (sprung acceleration, tyre force, shaft torque) come from the stateless
    "plant_signals" system (on the bus), which only schemes and the stepper read.
    """
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import VectorLogSink

    # The passive scheme's command is constant: compiled into the plant (no command inputs: each
    # variable of the plant costs at every evaluation; no position-mode branches; ~4 % of a
    # passive run), its source kept for the log.
    constant_command = PASSIVE_COMMAND if scheme_factory is None and scheme == "passive" else None
    if scheme_factory is None:
        schemes = load_schemes()
        if scheme not in schemes:
            raise KeyError(f"unknown scheme {scheme!r} (choose {', '.join(schemes)})")
        scheme_factory = schemes[scheme]

    builder = DiagramBuilder()
    if road_port_factory is not None:
        road_port = road_port_factory(builder)
    else:
        from drake_systems.road import add_road_source

        road_port = add_road_source(builder, road_spec, duration_s)
    if plant_engine is None:
        plant_engine = (
            PASSIVE_PLANT_ENGINE if constant_command is not None else DEFAULT_PLANT_ENGINE
        )
        if plant_engine == "numba":
            plant_engine = _numba_or_symbolic(params, constant_command)
    core = add_plant_core(
        builder, params, road_port, command=constant_command, plant_engine=plant_engine
    )
    systems, names = core["systems"], bus_names()
    handles = SchemeHandles(
        builder=builder,
        params=params,
        drive_command_input=core["command_input"],
        bus_port=None,
        bus_names=names,
        control_period_s=1.0 / params.control_rate_hz,
        systems=systems,
        bus_factory=lambda: add_bus(builder, params, core),
    )
    if constant_command is None:
        scheme_factory(builder, handles, params)
    else:
        from pydrake.systems.primitives import ConstantVectorSource

        source = builder.AddNamedSystem("scheme", ConstantVectorSource(list(constant_command)))
        builder.Connect(source.get_output_port(), core["command_input"])

    # One VectorLogSink of the raw states and inputs (RAW_NAMES), viewed per topic; the views
    # compute the bus signals from it after the run (TopicLog). Six sinks with a selection gain
    # each cost 6 publish events per sample (one sink was ~20 % faster overall); logging the raw
    # vector instead of the C++-evaluated bus is ~15 % faster again (passive sweep, RK3), and a
    # passive Diagram then has no bus systems at all (add_bus).
    from drake_systems.dynamics import PLANT_STATE_NAMES

    # The kinematics' input [plant output (state, powers), road, command] is logged as it is: the
    # raw vector is its state, road and command rows (the powers are logged but not used; a mux
    # or Demultiplexers of the log's own were slower: every subsystem adds cache entries that
    # each state change must invalidate).
    raw = core["kinematics_input"]
    n_x, o_in = len(PLANT_STATE_NAMES), core["plant_output"].size()
    select = list(range(n_x)) + list(range(o_in, o_in + len(ROAD_NAMES) + len(DRIVE_COMMAND_NAMES)))
    assert len(select) == len(RAW_NAMES)
    raw_sink = builder.AddNamedSystem("log raw", VectorLogSink(raw.size(), log_period_s))
    builder.Connect(raw, raw_sink.get_input_port())
    raw_bus = _RawBus(params)

    def bus_of(log):
        return raw_bus(_SelectedLog(log, select))

    loggers: dict[str, Any] = {}
    for name in SIMULATED_TOPICS:
        topic = TOPICS_BY_NAME[name]
        loggers[name] = TopicLog(
            raw_sink, [names.index(n) for n in topic.signal_names], name, bus_of
        )
    if handles.control_port is not None:
        topic = TOPICS_BY_NAME["/control"]
        sink = builder.AddNamedSystem(
            "log /control", VectorLogSink(len(topic.signals), log_period_s)
        )
        builder.Connect(handles.control_port, sink.get_input_port())
        loggers["/control"] = sink

    diagram = builder.Build()
    diagram.set_name(f"pals rig ({scheme})")
    named = dict(systems)
    for sub in diagram.GetSystems():
        named.setdefault(sub.get_name(), sub)
    return BuiltDiagram(
        diagram, loggers, named, params, scheme, names, duration_s, log_period_s, plant_engine
    )


def make_simulator(
    built: BuiltDiagram,
    integrator: str = DEFAULT_INTEGRATOR,
    accuracy: float = DEFAULT_ACCURACY,
    max_step_s: float = DEFAULT_MAX_STEP_S,
):
    """A Simulator at the equilibrium initial state with the chosen (error-controlled)
    integrator."""
    from pydrake.systems.analysis import ResetIntegratorFromFlags, Simulator

    if integrator not in INTEGRATORS:
        raise ValueError(f"unknown integrator {integrator!r} (choose {', '.join(INTEGRATORS)})")
    sim = Simulator(built.diagram)
    built.initial_state(sim.get_mutable_context())
    # Room for every sample up front: a VectorLog grows by reallocation (copies, page faults).
    n_samples = int(built.duration_s / built.log_period_s) + 2
    for sink in built.loggers.values():
        sink.FindMutableLog(sim.get_context()).Reserve(n_samples)
    integ = ResetIntegratorFromFlags(sim, integrator, max_step_s)
    if integrator in ERROR_CONTROLLED:
        integ.set_target_accuracy(accuracy)
    sim.Initialize()
    return sim


def simulate(
    built: BuiltDiagram,
    duration_s: float,
    integrator: str = DEFAULT_INTEGRATOR,
    progress: Callable[[float, float], None] | None = None,
    accuracy: float = DEFAULT_ACCURACY,
    max_step_s: float = DEFAULT_MAX_STEP_S,
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Run from equilibrium to ``duration_s``; topic -> (t_s [N], values [N, n_signals]).

    ``progress(t_s, duration_s)`` is called after each of ~100 ``AdvanceTo`` slices.
    """
    sim = make_simulator(built, integrator, accuracy, max_step_s)
    n_slices = 100 if progress is not None else 1
    for k in range(1, n_slices + 1):
        sim.AdvanceTo(duration_s * k / n_slices)
        if progress is not None:
            progress(sim.get_context().get_time(), duration_s)
    context = sim.get_context()
    out = {}
    for name, sink in built.loggers.items():
        data = sink.FindLog(context)
        out[name] = (np.array(data.sample_times()), np.array(data.data()).T)
    check_kinematics_range(built.params, out)
    return out


def check_kinematics_range(params: Parameters, topics) -> None:
    """Warn when theta_LW left the range the four-bar polynomials were fitted on.

    ``topics``: {topic name: (times [s], rows of the topic's signals)}, as :func:`simulate`
    returns them; only "/rig/suspension" is read.
    """
    from drake_systems.rig import KINEMATICS_RANGE_RAD

    topic = TOPICS_BY_NAME["/rig/suspension"]
    if "/rig/suspension" not in topics or not len(topics["/rig/suspension"][0]):
        return
    theta = topics["/rig/suspension"][1][:, topic.signal_names.index("lower_wishbone_angle_rad")]
    lo, hi = (params.wishbone_angle_eq_rad + r for r in KINEMATICS_RANGE_RAD)
    if theta.min() < lo or theta.max() > hi:
        log.warning(
            "theta_LW reached [%.3f, %.3f] rad, outside the kinematics fit [%.3f, %.3f] rad: "
            "the four-bar polynomials extrapolate there",
            theta.min(),
            theta.max(),
            lo,
            hi,
        )
