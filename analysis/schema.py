"""The one signal schema of pals: names, SI units and topics of every logged signal.

Standard library only: Drake output ports (``drake_systems``), MCAP channels, DBC signals
(``can_bridge/pals_rig.dbc``) and DataFrame columns (``analysis``) all take their names from
here, so a signal has the same name and unit wherever it appears.

Sign conventions (the CAN schema's, ``tests/files/can-schema.md``):

* vertical positions ``z`` are up positive, measured from static equilibrium;
* suspension deflection ``l_s = z_u - z_s`` (compression positive); the logged
  ``suspension_deflection_m`` is the increment ``l_s - l_s0`` from static equilibrium;
* tyre deflection ``l_t = z_r - z_u`` (compression positive), increment from equilibrium;
* sprung acceleration is gravity-removed, up positive (what the rig accelerometer reports).
"""

from __future__ import annotations

from dataclasses import dataclass

#: values of ``mode_of_operation`` (CiA 402 object 0x6060, modes of operation): cyclic
#: synchronous torque and cyclic synchronous position; the drive, the laws and the logs share them
MODE_TORQUE = 10
MODE_POSITION = 8


@dataclass(frozen=True)
class Signal:
    """One logged scalar signal.

    ``name`` carries the SI unit as its suffix where the unit is not obvious; ``unit`` is the SI
    unit string ("1" for dimensionless).
    """

    name: str
    unit: str
    topic: str
    description: str


@dataclass(frozen=True)
class Topic:
    """One MCAP channel / Drake logger: a fixed, ordered group of signals sampled together."""

    name: str
    description: str
    signals: tuple[Signal, ...]

    @property
    def signal_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.signals)


def _topic(name: str, description: str, *rows: tuple[str, str, str]) -> Topic:
    return Topic(name, description, tuple(Signal(n, u, name, d) for n, u, d in rows))


BODY = _topic(
    "/rig/body",
    "Sprung mass (chassis on the carriage/rail).",
    ("sprung_position_m", "m", "sprung-mass vertical position z_s from equilibrium, up positive"),
    ("sprung_velocity_m_s", "m/s", "sprung-mass vertical velocity dz_s/dt"),
    ("sprung_acceleration_m_s2", "m/s^2", "sprung-mass vertical acceleration, gravity removed"),
)

WHEEL = _topic(
    "/rig/wheel",
    "Unsprung mass (wheel/upright) and tyre.",
    (
        "unsprung_position_m",
        "m",
        "wheel-centre vertical position z_u from equilibrium, up positive",
    ),
    ("unsprung_velocity_m_s", "m/s", "wheel-centre vertical velocity dz_u/dt"),
    ("wheel_scrub_m", "m", "wheel-centre lateral displacement from equilibrium (scrub)"),
    ("tyre_deflection_m", "m", "tyre deflection increment l_t - l_t0 (compression positive)"),
    ("tyre_force_N", "N", "vertical tyre force F_tz (>= 0: the tyre carries no tension)"),
    ("tyre_lateral_force_N", "N", "lateral tyre/plate friction force F_ty on the wheel"),
)

SUSPENSION = _topic(
    "/rig/suspension",
    "Suspension linkage (lower wishbone, strut, rocker geometry).",
    ("suspension_deflection_m", "m", "suspension deflection increment l_s - l_s0 (compression +)"),
    ("suspension_velocity_m_s", "m/s", "rate of suspension deflection dl_s/dt"),
    ("lower_wishbone_angle_rad", "rad", "lower-wishbone angle theta_LW"),
    ("strut_force_N", "N", "spring-damper force along G-E (compression positive)"),
)

ROAD = _topic(
    "/rig/road",
    "Road (cam) displacement under the tyre.",
    ("road_position_m", "m", "road/cam displacement z_r, up positive"),
    ("road_velocity_m_s", "m/s", "road/cam velocity dz_r/dt"),
)

SHAFT = _topic(
    "/actuator/shaft",
    "Low-speed shaft (LSS), backlash and rocker.",
    ("lss_angle_rad", "rad", "motor-side LSS angle theta_LSS from equilibrium (= theta_HSS / 40)"),
    ("lss_speed_rad_s", "rad/s", "motor-side LSS speed"),
    ("rocker_angle_rad", "rad", "rocker angle theta_RC from equilibrium"),
    ("rocker_speed_rad_s", "rad/s", "rocker angular speed"),
    ("backlash_angle_rad", "rad", "backlash angle theta_b in [-alpha, +alpha]"),
    (
        "backlash_contact",
        "1",
        "-1 / 0 / +1: in contact at -alpha, in the gap, in contact at +alpha",
    ),
    ("rocker_torque_Nm", "N*m", "torque T_RC the LSS applies to the rocker (= T_s)"),
    ("lss_torque_Nm", "N*m", "gearbox output torque T_LSS"),
)

DRIVE = _topic(
    "/actuator/drive",
    "PMSM servo drive (CiA 402): currents, torque, speed, commands.",
    ("hss_speed_rad_s", "rad/s", "motor (high-speed shaft) speed omega_HSS"),
    ("iq_A", "A", "q-axis current i_q"),
    ("iq_ref_A", "A", "q-axis current reference i_q* (after clamp and filter)"),
    ("electromagnetic_torque_Nm", "N*m", "T_em = K_e * i_q at the motor shaft"),
    ("vq_V", "V", "q-axis voltage v_q"),
    ("pmsm_power_W", "W", "P = T_em*omega_HSS + 1.5*R_s*i_q^2 (motoring > 0)"),
    ("mode_of_operation", "1", "CiA 402 mode: 10 cyclic sync. torque, 8 cyclic sync. position"),
    ("target_torque_Nm", "N*m", "target torque at the motor shaft (mode 10)"),
    ("target_lss_angle_rad", "rad", "target LSS angle (mode 8), from equilibrium"),
)

CONTROL = _topic(
    "/control",
    "Outer-loop controller (H-infinity) output.",
    ("control_effort", "1", "H-inf output: rocker torque T_RC* [N*m] or dl_TOR* [m], see scheme"),
    ("rocker_torque_ref_Nm", "N*m", "rocker torque reference T_RC* (torque scheme)"),
    ("lss_angle_ref_rad", "rad", "LSS angle reference dtheta_LSS* (position scheme)"),
)

# CANopen state and network-management fields of the bus (tests/files/can-schema.md) that are
# not physical quantities: dimensionless, decoded by the DBC, logged by the gateway.
DRIVE_STATE = _topic(
    "/can/drive_state",
    "CiA 402 drive state words (node 1), raw bit fields and codes.",
    ("controlword", "1", "controlword 0x6040 (RPDO1), CiA 402 state-machine commands"),
    ("statusword", "1", "statusword 0x6041 (TPDO1), CiA 402 state bits"),
    ("mode_of_operation_display", "1", "modes of operation display 0x6061 (TPDO2)"),
    ("drive_tpdo2_reserved", "1", "reserved byte 7 of drive TPDO2 (0)"),
)

NETWORK = _topic(
    "/can/network",
    "CiA 301 network management: NMT, SYNC, EMCY, heartbeats, sample counters.",
    ("nmt_command", "1", "NMT command specifier (0x01 start, 0x02 stop, 0x80, 0x81, 0x82)"),
    ("nmt_node_id", "1", "node-ID an NMT command addresses (0 = all)"),
    (
        "sync_counter",
        "1",
        "SYNC counter 1..240 (empty, NaN, where the SYNC carries no counter byte)",
    ),
    ("heartbeat_nmt_state", "1", "NMT state in a heartbeat (0 boot-up, 4, 5 operational, 0x7F)"),
    ("emcy_error_code", "1", "EMCY error code"),
    ("emcy_error_register", "1", "EMCY error register (0x1001)"),
    ("emcy_vendor_data", "1", "EMCY manufacturer-specific 5 bytes as one little-endian integer"),
    ("rig_io_sample_counter", "1", "rig I/O TPDO1 sample counter (wraps at 256)"),
)

TOPICS: tuple[Topic, ...] = (
    BODY,
    WHEEL,
    SUSPENSION,
    ROAD,
    SHAFT,
    DRIVE,
    CONTROL,
    DRIVE_STATE,
    NETWORK,
)
TOPICS_BY_NAME: dict[str, Topic] = {t.name: t for t in TOPICS}
SIGNALS: dict[str, Signal] = {s.name: s for t in TOPICS for s in t.signals}

#: The signals a rig log over CAN carries (node 1 drive TPDOs, node 2 rig I/O TPDO1), by the
#: schema name they decode to. The DBC in ``can_bridge`` uses exactly these names.
CAN_MEASURED = (
    "sprung_acceleration_m_s2",
    "suspension_deflection_m",
    "road_position_m",
    "hss_speed_rad_s",
    "lss_angle_rad",
    "iq_A",
    "electromagnetic_torque_Nm",
)

#: Time column of every DataFrame: seconds from the log's first sample.
TIME = "time_s"


def topic_of(signal_name: str) -> str:
    """Topic a signal belongs to (``KeyError`` for a name outside the schema)."""
    return SIGNALS[signal_name].topic


def unit_of(signal_name: str) -> str:
    return SIGNALS[signal_name].unit
