"""Re-export of :mod:`analysis.parameters` (the rig's parameter table moved to the bottom layer).

Import from ``analysis.parameters``; this module goes once every caller does.
"""

from analysis.parameters import *  # noqa: F401,F403
from analysis.parameters import (  # noqa: F401
    DEFAULT,
    KINEMATICS_RANGE_RAD,
    RPM,
    ParameterError,
    Parameters,
    Range,
    check_values,
    parse_overrides,
)
