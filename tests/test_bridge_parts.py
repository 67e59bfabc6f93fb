"""pals_cli composes the bridge: can_bridge knows the nodes' protocols, not the rig or the law.

can_bridge builds only its protocol-test parts (inertia plant, deflection-rate law) and refuses
the others with one clear error; the H-inf law reaches the controller node as a ``SchemeStep``
handed in by ``pals_cli.bridge_parts``, which builds it without pydrake.
"""

from __future__ import annotations

import no_pydrake
import pytest

from analysis.errors import ConfigError
from can_bridge.cia402 import MODE_POSITION, MODE_TORQUE
from can_bridge.controller_node import DeflectionRateLaw, HinfLaw
from can_bridge.drive_node import InertiaPlant
from can_bridge.run import RunConfig, protocol_law, protocol_plant


def test_can_bridge_builds_its_protocol_parts_only():
    assert isinstance(protocol_plant(RunConfig(plant="inertia"), {}), InertiaPlant)
    law = protocol_law(RunConfig(scheme="position", law="test", rate_hz=100.0), {})
    assert isinstance(law, DeflectionRateLaw) and law.mode == MODE_POSITION
    assert law.period_s == pytest.approx(0.01)
    with pytest.raises(ConfigError, match="plant_factory"):
        protocol_plant(RunConfig(plant="rig"), {})
    with pytest.raises(ConfigError, match="law_factory"):
        protocol_law(RunConfig(law="hinf"), {})
    with pytest.raises(ConfigError, match="unknown plant"):
        protocol_plant(RunConfig(plant="nope"), {})
    with pytest.raises(ConfigError, match="unknown scheme"):
        protocol_law(RunConfig(scheme="passive", law="test"), {})


class _Step:
    """A SchemeStep that records its inputs: command = [mode, 2 y1, 3 y2]."""

    period_s = 0.004

    def __init__(self):
        self.seen, self.resets = [], 0

    def reset(self):
        self.resets += 1

    def step(self, y):
        self.seen.append(list(y))
        return [10.0, 2.0 * y[0], 3.0 * y[1]], [y[0], y[1], -y[0]]


def test_hinf_law_feeds_the_scheme_the_two_measurements_in_order():
    ctl = _Step()
    law = HinfLaw("torque", ctl)
    assert law.mode == MODE_TORQUE and law.period_s == 0.004
    y = {"suspension_deflection_m": 0.01, "sprung_acceleration_m_s2": -2.0, "iq_A": 5.0}
    assert law.step(y) == (pytest.approx(0.02), pytest.approx(-6.0))
    assert ctl.seen == [[0.01, -2.0]] and law.last_control == (0.01, -2.0, -0.01)
    law.reset()
    assert ctl.resets == 1
    assert HinfLaw("position", ctl).mode == MODE_POSITION
    with pytest.raises(ValueError):
        HinfLaw("passive", ctl)


def test_the_hinf_law_is_built_without_pydrake(tmp_path):
    script = """
        from pals_cli.bridge_parts import make_law, make_plant
        law = make_law("position", "hinf", 200.0)
        t, a = law.step({"suspension_deflection_m": 0.002, "sprung_acceleration_m_s2": 0.5})
        plant = make_plant("inertia")
        print(type(law).__name__, type(law.ctl).__module__, law.period_s, t == 0.0, a != 0.0,
              type(plant).__name__)
    """
    env = {"PALS_CACHE_DIR": str(tmp_path), "PATH": "/usr/bin:/bin"}
    proc = no_pydrake.run(script, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == [
        "HinfLaw",
        "drake_systems.hinf_law",
        "0.005",
        "True",
        "True",
        "InertiaPlant",
    ]


def test_the_rig_plant_needs_the_caller_and_is_checked_first():
    from pals_cli.bridge_parts import make_law, make_plant

    with pytest.raises(ConfigError, match="unknown plant engine"):
        make_plant("rig", "harmonic", engine="fast")
    with pytest.raises(ConfigError, match="unknown law"):
        make_law("torque", "pid")
    with pytest.raises(ConfigError, match="unknown road"):
        make_plant("rig", "cobbles")
