"""The Drake source that plays a road (cam) profile under the tyre.

The road specs and their numpy profiles live in :mod:`analysis.roads` (every layer reads them).
"""

from __future__ import annotations

from analysis.roads import RoadSpec, road_profile


def add_road_source(builder, spec: RoadSpec, duration_s: float, dt_s: float = 1e-3):
    """Add a C++ ``TrajectorySource`` named "road" and return its output port ``[z_r, dz_r/dt]``.

    The road is sampled every ``dt_s`` and stored as a cubic Hermite ``PiecewisePolynomial``
    (values and exact velocities at the knots, so the output velocity is the true one at every
    knot and the interpolation error is ~(2 pi f dt)^4 / 384 of the amplitude: < 1e-5 up to
    28 Hz at 1 ms). ``output_derivative_order=1`` makes the port [z_r, dz_r/dt]; no Python runs
    per step. Beyond the last knot (0.1 s past ``duration_s``) the road holds still.
    """
    from pydrake.systems.primitives import TrajectorySource
    from pydrake.trajectories import PiecewisePolynomial

    t, z, zd = road_profile(spec, duration_s + 0.1, dt_s)
    traj = PiecewisePolynomial.CubicHermite(t, z.reshape(1, -1), zd.reshape(1, -1))
    source = builder.AddNamedSystem("road", TrajectorySource(traj, output_derivative_order=1))
    return source.get_output_port(0)
