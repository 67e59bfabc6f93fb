"""The fast engine of ``pals simulate``: the rig Diagram's model run in compiled code.

The continuous plant, its bus and the position law's geometry are the Diagram's own Expressions
compiled by :mod:`drake_systems.compiled_stepper` (with the road's cubic Hermite), integrated by
an embedded Tsitouras 5(4) pair (:func:`integrator_source`), every parameter read at run time
from one vector ``q`` (:mod:`drake_systems.engine_params`): one compiled module per model
structure, cached on disk, shared by every parameter set. The discrete part is the scheme's law
(:class:`drake_systems.hinf_law.SchemeLaw`'s matrices) stepped at the Diagram's SYNC instants with
its semantics (the command latched one SYNC late, the CSP ramp, the log before the updates), in
the compiled loop ``run_sync``; ``compiled_law=False`` calls ``SchemeLaw.compute`` instead.
The index ``engine_index_<structure key>.json`` names the module (and its kernels built ahead
of time, :mod:`drake_systems.engine_aot`, which a warm start runs without numba);
``engine_laws_<values key>.json`` holds the laws: a warm start imports neither pydrake nor
python-control. Timing semantics and figures: docs/fast-engine.md.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import logging
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from analysis.errors import PalsError
from analysis.parameters import Parameters
from analysis.schema import TOPICS_BY_NAME
from drake_systems.engine_params import (
    STAGE_ROWS,
    base_vector,
    cache_dir,
    entry_point,
    import_module_file,
    structure_key,
)

log = logging.getLogger(__name__)

#: Tolerances of the embedded Dormand-Prince 5(4) (per state, in the state's SI unit): tight
#: enough that the 0/+-1 backlash contact flag, which flips at samples where the key creeps
#: along a stop, keeps its RMS within 1e-3 of the tight Simulator (docs/fast-engine.md).
DEFAULT_RTOL = 1e-7
DEFAULT_ATOL = 1e-10
#: rtol's scale per state in the error norm (any state not named: 1): the drive's current and
#: velocity loop states (i_q [A], the current PI integral [V], the velocity PI integral [A],
#: i_q* [A], the speed reference [rad/s]) at 30 rtol. Their local errors decay within the
#: loops' time constants instead of accumulating as the mechanical states' do; atol stays, so a
#: current near zero (at rest) is resolved as before. Evaluations saved and the margins kept
#: against the tight Simulator: docs/fast-engine.md, "Per-state rtol".
RTOL_SCALE = {
    "iq": 30.0,
    "current_integral_V": 30.0,
    "velocity_integral_A": 30.0,
    "iq_ref": 30.0,
    "lss_speed_ref_rad_s": 30.0,
}

#: What the metadata's ``plant_engine`` records for a fast run
PLANT_ENGINE = "compiled"
#: The schemes the fast engine has a compiled law for (any other runs on ``--engine drake``)
FAST_SCHEMES = ("passive", "torque", "position")
#: Road samples [s]: ``road.add_road_source``'s default, which the Diagram interpolates
ROAD_DT_S = 1e-3

# Tsitouras 5(4) (Ch. Tsitouras, Comput. Math. Appl. 62 (2011) 770-775; the coefficients as
# OrdinaryDiffEq's Tsit5 writes them): stages 0-5, the 5th-order weights as stage 6 (f at the new
# point: FSAL), the error weights (b - b_hat) and the free 4th-order dense output
# y(t + th h) = x + h sum_i b_i(th) k_i, b_i(th) = sum_m P[m][i] th^(m + 1). The same accuracy as
# the bridge's Dormand-Prince 5(4) at ~10 % fewer evaluations here (docs/fast-engine.md).
TSIT5_C = (0.0, 0.161, 0.327, 0.9, 0.9800255409045097, 1.0, 1.0)
TSIT5_A = {
    1: {0: 0.161},
    2: {0: -0.008480655492356989, 1: 0.335480655492357},
    3: {0: 2.8971530571054935, 1: -6.359448489975075, 2: 4.3622954328695815},
    4: {
        0: 5.325864828439257,
        1: -11.748883564062828,
        2: 7.4955393428898365,
        3: -0.09249506636175525,
    },
    5: {
        0: 5.86145544294642,
        1: -12.92096931784711,
        2: 8.159367898576159,
        3: -0.071584973281401,
        4: -0.028269050394068383,
    },
    6: {
        0: 0.09646076681806523,
        1: 0.01,
        2: 0.4798896504144996,
        3: 1.379008574103742,
        4: -3.290069515436081,
        5: 2.324710524099774,
    },
}
TSIT5_E = {
    0: -0.00178001105222577714,
    1: -0.0008164344596567469,
    2: 0.007880878010261995,
    3: -0.1447110071732629,
    4: 0.5823571654525552,
    5: -0.45808210592918697,
    6: 0.015151515151515152,
}
TSIT5_P = (
    {0: 1.0},
    {
        0: -2.763706197274826,
        1: 0.13169999999999998,
        2: 3.9302962368947516,
        3: -12.411077166933676,
        4: 37.50931341651104,
        5: -27.896526289197286,
        6: 1.5,
    },
    {
        0: 2.9132554618219126,
        1: -0.2234,
        2: -5.941033872131505,
        3: 30.33818863028232,
        4: -88.1789048947664,
        5: 65.09189467479366,
        6: -4.0,
    },
    {
        0: -1.0530884977290216,
        1: 0.1017,
        2: 2.490627285651253,
        3: -16.548102889244902,
        4: 47.37952196281928,
        5: -34.87065786149661,
        6: 2.5,
    },
)


def integrator_source() -> str:
    """``tsit5_dense`` and ``tsit5_advance``: the tableau above written out by
    ``compiled_stepper.pair_source``, with the contract of its ``dense_rows`` and ``advance``."""
    from drake_systems.compiled_stepper import pair_source

    return pair_source(
        TSIT5_A,
        TSIT5_C,
        TSIT5_E,
        TSIT5_P,
        name="Tsitouras 5(4)",
        advance="tsit5_advance",
        dense="tsit5_dense",
    )


# Appended to compiled_stepper.stepper_source (plant, bus, road_eval, the integrator are module
# globals there, so numba's on-disk cache holds; a jitted function passed as an argument would not).
_KERNEL_SOURCE = '''

@numba.njit(cache=True, fastmath=False, error_model="numpy")
def advance_logged(x, t, t_end, command, slope, q, log_t, raw, row0, road_dt, road_z, road_zd, h,
                   rtol, atol, h_max, k, xs, y, r, c, stats, cs, bus_out, first):
    """From t to t_end with the command held (its target angle ramping at ``slope`` [rad/s] from
    command[2] at t); at each log_t (in (t, t_end], ascending) the raw row
    [state, road, command] goes to raw[row0 + j]; at t_end, bus_out gets the signals a law
    samples (``compiled_stepper.MEASURED``); first[0]: the first accepted step size [s].
    Returns the next step size (-1.0: the step size underflowed)."""
    n = x.shape[0]
    a0 = command[2]
    cs[0] = command[0]
    cs[1] = command[1]
    cs[2] = a0
    h = tsit5_advance(x, t, t_end, cs, slope, q, road_dt, road_z, road_zd, h, rtol, atol, h_max,
                      k, xs, y, r, c, stats, log_t, raw, row0, first)
    if h < 0.0:
        return h
    for j in range(log_t.shape[0]):
        tj = log_t[j]
        row = row0 + j
        road_eval(tj, road_dt, road_z, road_zd, r)
        raw[row, n] = r[0]
        raw[row, n + 1] = r[1]
        raw[row, n + 2] = command[0]
        raw[row, n + 3] = command[1]
        raw[row, n + 4] = a0 + slope * (tj - t)
    road_eval(t_end, road_dt, road_z, road_zd, r)
    cs[2] = a0 + slope * (t_end - t)
    measure(x, r, cs, q, y, bus_out)
    return h


@numba.njit(cache=True, fastmath=False, error_model="numpy")
def run_sync(k0, k1, x, q, edges, starts, log_t, raw, control, position, period, la, lb, lc, ld,
             xc, xn, gear, epsilon, k_lss, latch, road_dt, road_z, road_zd, rtol, atol, h_max, k,
             xs, y, r, c, stats, cs, bus_out, g, command, new):
    """SYNC periods k0..k1-1 of a scheme: at each SYNC the law (u = C xc + D y, xc' = A xc + B y
    on y = [deflection, sprung acceleration] from the bus), then the period with the latched
    command (advance_logged). latch: [held command (3), stored command (3), ramp start, ramp
    rate, step size, first step size]: the hold, the law's command state, the CSP ramp hold,
    the integrator (a period starts with the size of the previous period's first accepted
    step: the same transient after a command step; the carried size rejects ~2 steps).
    Returns the first SYNC not done: k1, or the failing one."""
    nc = xc.shape[0]
    for kk in range(k0, k1):
        y0 = bus_out[0]
        y1 = bus_out[1]
        u = ld[0, 0] * y0 + ld[0, 1] * y1
        for i in range(nc):
            u += lc[0, i] * xc[i]
        for i in range(nc):
            acc = lb[i, 0] * y0 + lb[i, 1] * y1
            for j in range(nc):
                acc += la[i, j] * xc[j]
            xn[i] = acc
        for i in range(nc):
            xc[i] = xn[i]
        if position:
            geometry_terms(y0, q, g)
            target = g[1] + u / (epsilon * g[0])
            new[0] = 8.0
            new[1] = 0.0
            new[2] = target
            c0 = u
            c1 = k_lss * u / g[0]
            c2 = target
        else:
            new[0] = 10.0
            new[1] = u / gear
            new[2] = 0.0
            c0 = u
            c1 = u
            c2 = 0.0
        # simultaneous updates read pre-update values: the hold latches SYNC k-1's command (and
        # the CSP ramp from SYNC k-2's target to SYNC k-1's), the law stores SYNC k's
        command[0] = latch[3]
        command[1] = latch[4]
        if position:
            command[2] = latch[6]
            slope = latch[7]
            latch[6] = latch[5]
            latch[7] = (new[2] - latch[5]) / period
        else:
            command[2] = latch[5]
            slope = 0.0
        for i in range(3):
            latch[i] = latch[3 + i]
            latch[3 + i] = new[i]
        j0 = starts[kk]
        j1 = starts[kk + 1]
        for j in range(j0, j1):
            control[j, 0] = c0
            control[j, 1] = c1
            control[j, 2] = c2
        h0 = latch[9] if latch[9] > 0.0 else latch[8]
        h = advance_logged(x, edges[kk], edges[kk + 1], command, slope, q, log_t[j0:j1], raw, j0,
                           road_dt, road_z, road_zd, h0, rtol, atol, h_max, k, xs, y, r, c,
                           stats, cs, bus_out, latch[9:10])
        if not h > 0.0:
            return kk
        for i in range(x.shape[0]):
            if not math.isfinite(x[i]):
                return kk
        latch[8] = h
    return k1
'''


def rtol_vector(rtol: float, scale: dict[str, float] | None = None) -> np.ndarray:
    """The integrator's relative tolerance per plant state (``dynamics.PLANT_STATE_NAMES``):
    ``rtol`` times the state's ``scale`` (default :data:`RTOL_SCALE`; 1 for a state not named)."""
    from drake_systems.dynamics import PLANT_STATE_NAMES

    scale = RTOL_SCALE if scale is None else scale
    unknown = set(scale) - set(PLANT_STATE_NAMES)
    if unknown:
        raise ValueError(f"rtol scale for states the plant has not: {sorted(unknown)}")
    return np.array([float(rtol) * float(scale.get(n, 1.0)) for n in PLANT_STATE_NAMES])


def geometry_functions(view) -> list:
    """``geometry_terms(dl, q, g)``: g = [beta(dl) m/rad, theta_RC(dl) - theta_RC0 rad], the
    position law's geometry (``hinf_law.SchemeLaw``: ``Geometry.beta_lss`` and ``rocker_angle_rad``
    at the measured deflection dl [m]), from ``Geometry.kinematics`` as Expressions of the
    parameters ``view`` (``engine_params.SymbolicParameters``): a function spec of
    ``compiled_stepper.stepper_source``."""
    import pydrake.symbolic as sym

    from drake_systems.geometry import Geometry
    from drake_systems.symbolic_ops import SYMBOLIC_OPS

    geometry = Geometry(view)
    dl = sym.Variable("dl")
    # Geometry.theta_from_deflection (the clamped arcsine) and Geometry._fd's central stencil
    length, theta_eq = view.wishbone_length_m, view.wishbone_angle_eq_rad
    z0 = length * sym.sin(theta_eq)
    theta = sym.asin(sym.min(1.0, sym.max(-1.0, (dl + z0) / length)))
    step = 1e-5
    fp, fm = (
        geometry.kinematics(theta + step, SYMBOLIC_OPS),
        geometry.kinematics(theta - step, SYMBOLIC_OPS),
    )
    beta = ((fp.wheel_z - fm.wheel_z) / (2 * step)) / (
        (fp.rocker_angle - fm.rocker_angle) / (2 * step)
    )
    rocker0 = geometry.kinematics(theta_eq + 0.0 * dl, SYMBOLIC_OPS).rocker_angle
    rocker = geometry.kinematics(theta, SYMBOLIC_OPS).rocker_angle - rocker0
    return [("def geometry_terms(dl, q, g):", [beta, rocker], [(dl, "dl")], ["g[0]", "g[1]"])]


def engine_source(params: Parameters) -> tuple[str, dict]:
    """(module source, layout): :func:`compiled_stepper.stepper_source` with the position law's
    geometry (:func:`geometry_functions`), ``advance_logged`` and ``run_sync``, for the
    structure of ``params`` (its values are read from ``q`` at run time)."""
    from drake_systems.compiled_stepper import stepper_source

    src, layout = stepper_source(params, extra=geometry_functions)
    return src + integrator_source() + _KERNEL_SOURCE, layout


def model_key(params: Parameters) -> str:
    """The engine's cache key: the structure of ``params`` (``engine_params.structure_key``:
    the model's code, numba's and numpy's versions, which parameters are zero), not its values."""
    return structure_key(params)


def _values_key(params: Parameters) -> str:
    """Key of what depends on the values too (the laws): the structure and every value."""
    return hashlib.sha256((structure_key(params) + repr(params)).encode()).hexdigest()[:24]


def _index_path(params: Parameters) -> Path:
    return cache_dir() / f"engine_index_{model_key(params)}.json"


def _laws_path(params: Parameters) -> Path:
    return cache_dir() / f"engine_laws_{_values_key(params)}.json"


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _read_index(params: Parameters) -> dict:
    return _read_json(_index_path(params))


def update_json(path: Path, update: dict) -> None:
    """Merge ``update`` into the JSON file (atomically: a concurrent reader sees the old or new
    file). A file that cannot be written costs the next run its warm start only: one warning."""
    doc = _read_json(path)
    doc.update(update)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps(doc))
        os.replace(tmp, path)
    except OSError as exc:
        log.warning(
            "fast engine index %s not written (%s): the next run generates it again", path, exc
        )


def _write_index(params: Parameters, update: dict) -> None:
    update_json(_index_path(params), update)


def is_warm(params: Parameters) -> bool:
    """Whether the engine of ``params``' structure is generated and indexed already (a run
    starts without the generation and compile a new structure costs; any values)."""
    entry = _read_index(params).get("module")
    return bool(entry) and Path(entry["path"]).is_file()


def engine_for(scheme: str) -> str:
    """The engine a run of ``scheme`` should take by default (``SimulationConfig.engine``):
    "fast" for every scheme with a fast law, else "drake"."""
    return "fast" if scheme in FAST_SCHEMES else "drake"


def needs_pydrake(params: Parameters, engine: str) -> bool:
    """Whether a run of ``engine`` ("fast" or "drake") on ``params`` needs pydrake and it is not
    installed: the Simulator always does, the fast engine only to generate a new structure."""
    if importlib.util.find_spec("pydrake") is not None:
        return False
    return engine != "fast" or not is_warm(params)


def _generated_module(params: Parameters):
    """(module, layout): the generated module named by the index for :func:`model_key` (no
    pydrake needed), else generated from the Expressions, written and indexed."""
    entry = _read_index(params).get("module")
    if entry and Path(entry["path"]).is_file():
        try:
            return import_module_file(entry["path"], entry["name"]), entry["layout"]
        except Exception as exc:  # a damaged cache file: generate it again
            log.warning(
                "fast engine cache %s unusable (%s): generating it again", entry["path"], exc
            )
    from drake_systems.compiled_plant import load_generated

    src, layout = engine_source(params)
    module = load_generated(src, "engine")
    _write_index(
        params, {"module": {"path": module.__file__, "name": module.__name__, "layout": layout}}
    )
    return module, layout


def init_numba_target() -> None:
    """Initialise numba's CPU target (its registries, once a process) without its BLAS probe.

    Loading numba's array registries imports ``scipy.linalg.cython_blas`` only to set a flag
    that picks BLAS for ``np.correlate``/``np.convolve`` (its own loop otherwise); that import
    (scipy.linalg, and numpy.f2py through scipy's array-API shim) is ~half of a warm start's
    CPU, and nothing the engine compiles uses BLAS. The probe sees scipy's BLAS as missing, as
    without scipy; numba's linear-algebra functions still import it when one is compiled.
    A process that imported scipy.linalg already loses nothing: the probe runs as usual.
    """
    import numba.core.registry

    blocked = "scipy.linalg.cython_blas"
    if "scipy.linalg" in sys.modules or blocked in sys.modules:
        numba.core.registry.cpu_target.target_context.refresh()
        return
    sys.modules[blocked] = None  # import raises ImportError: the probe's "no BLAS" answer
    try:
        numba.core.registry.cpu_target.target_context.refresh()
    finally:
        if sys.modules.get(blocked, False) is None:
            del sys.modules[blocked]


_MODULES: dict[str, tuple] = {}
_KERNELS: dict[str, tuple] = {}


def forget_modules() -> None:
    """Drop the modules this process holds (tests: a new cache directory)."""
    _MODULES.clear()
    _KERNELS.clear()


def engine_module(params: Parameters):
    """(module, layout) of :func:`engine_source` for ``params``' structure, compiled (or loaded
    from numba's cache); one per structure and process, whatever the values."""
    key = model_key(params)
    if key in _MODULES:
        return _MODULES[key]
    init_numba_target()
    module, layout = _generated_module(params)
    n_x, n_out, n_q = layout["n_state"], layout["n_work"], layout["n_q"]
    z3, q = np.zeros(3), np.ones(n_q)
    module.advance_logged(
        np.zeros(n_x),
        0.0,
        1e-4,
        z3,
        0.0,
        q,
        np.array([1e-4]),
        np.zeros((1, n_x + 5)),
        0,
        ROAD_DT_S,
        z3,
        z3,
        1e-4,
        np.full(n_x, 1e-6),
        1e-9,
        1e-3,
        np.zeros((STAGE_ROWS, n_x)),
        np.zeros(n_x),
        np.zeros(n_out),
        np.zeros(2),
        z3.copy(),
        np.zeros(3),
        z3.copy(),
        np.zeros(2),
        np.zeros(1),
    )
    z2 = np.zeros((1, 2))
    module.run_sync(
        0,
        0,
        np.zeros(n_x),
        q,
        np.zeros(2),
        np.zeros(2, dtype=np.int64),
        np.zeros(1),
        np.zeros((1, n_x + 5)),
        np.zeros((1, 3)),
        True,
        5e-3,
        np.zeros((1, 1)),
        z2.T.copy(),
        np.zeros((1, 1)),
        z2,
        np.zeros(1),
        np.zeros(1),
        1.0,
        1.0,
        1.0,
        np.zeros(10),
        ROAD_DT_S,
        z3,
        z3,
        np.full(n_x, 1e-6),
        1e-9,
        1e-3,
        np.zeros((STAGE_ROWS, n_x)),
        np.zeros(n_x),
        np.zeros(n_out),
        np.zeros(2),
        z3.copy(),
        np.zeros(3),
        z3.copy(),
        np.zeros(2),
        np.zeros(2),
        np.zeros(3),
        np.zeros(3),
    )
    # The two kernels a run calls from Python as well: loaded from numba's cache, a kernel has a
    # signature only once called, and the ahead-of-time build needs every export's (a passive
    # run never calls measure)
    module.road_eval(0.0, ROAD_DT_S, z3, z3, np.zeros(2))
    module.measure(np.zeros(n_x), np.zeros(2), z3, q, np.zeros(n_out), np.zeros(2))
    log.debug("compiled engine %s", module.__file__)
    _MODULES[key] = (module, layout)
    return module, layout


def run_kernels(params: Parameters):
    """(kernels, layout): what a run calls for ``params``' structure: the ahead-of-time build
    (:mod:`drake_systems.engine_aot`, no numba imported) when the index names one, else
    :func:`engine_module`'s JIT module (the same functions, the same results)."""
    from drake_systems import engine_aot

    key = model_key(params)
    if key in _KERNELS:
        return _KERNELS[key]
    if engine_aot.mode() != "off":
        index = _read_index(params)
        entry, module_entry = index.get("aot") or {}, index.get("module")
        if module_entry and engine_aot.usable(entry):  # built on this CPU
            try:
                _KERNELS[key] = (engine_aot.load(entry), module_entry["layout"])
                return _KERNELS[key]
            except Exception as exc:  # another Python, a damaged file: the JIT module serves
                log.warning("fast engine build %s unusable (%s): JIT module", entry["path"], exc)
    return engine_module(params)


def start_ahead_of_time_build(params: Parameters) -> bool:
    """Start the ahead-of-time build of ``params``' structure (``engine_aot``: detached, or in
    this process with ``PALS_ENGINE_AOT=sync``) unless it exists, runs, failed or is turned
    off; needs the JIT module loaded in this process (its signatures). True if started, or if
    a build of the same source was there already (then indexed)."""
    from drake_systems import engine_aot

    key = model_key(params)
    if engine_aot.mode() == "off" or key not in _MODULES:
        return False
    index = _read_index(params)
    entry = index.get("aot")
    if engine_aot.usable(entry) or engine_aot.pending(entry):
        return False
    module, _ = _MODULES[key]
    try:
        signatures = {
            fn: engine_aot.signature_text(getattr(module, fn)) for fn in engine_aot.EXPORTS
        }
    except (AttributeError, ValueError) as exc:
        log.info("no ahead-of-time build (%s)", exc)
        return False
    name = engine_aot.build_name(module.__name__, signatures)
    built = engine_aot.existing(cache_dir(), name)
    if built is not None:  # built for another structure key with the same generated source
        _write_index(params, {"aot": built})
        return True
    spec = {
        "source": module.__file__,
        "signatures": signatures,
        "name": name,
        "out_dir": str(cache_dir()),
    }
    _write_index(params, {"aot": {"started": time.time()}})
    try:
        engine_aot.start(spec, _index_path(params), sync=engine_aot.mode() == "sync")
    except OSError as exc:  # a cache directory it cannot write, no process to start: JIT serves
        log.warning("fast engine ahead-of-time build not started (%s)", exc)
        return False
    return True


def parameter_vector(params: Parameters, module, layout) -> np.ndarray:
    """The vector ``q`` the engine reads ``params`` from: the base values
    (``engine_params.base_vector``) and the parameter-only values ``module.derive`` computes."""
    q = base_vector(params, layout["q_names"], layout["n_q"])
    with np.errstate(all="ignore"):
        module.derive(q)
    return q


@dataclass(frozen=True)
class LawData:
    """What the compiled loop needs of a :class:`drake_systems.hinf_law.SchemeLaw`: its discrete
    controller (x' = A x + B y, u = C x + D y at ``period_s`` [s]) and the backlash compensation
    ``epsilon`` (1). Kept in a file per parameter set, so a warm start imports no python-control."""

    scheme: str
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    period_s: float
    epsilon: float

    @property
    def nstates(self) -> int:
        return self.A.shape[0]

    @classmethod
    def of(cls, law) -> "LawData":
        k = law.controller
        return cls(
            law.scheme,
            *(np.array(np.atleast_2d(m), dtype=float) for m in (k.A, k.B, k.C, k.D)),
            float(law.period_s),
            float(law.epsilon),
        )

    def as_json(self) -> dict:
        return {
            "A": self.A.tolist(),
            "B": self.B.tolist(),
            "C": self.C.tolist(),
            "D": self.D.tolist(),
            "period_s": self.period_s,
            "epsilon": self.epsilon,
        }

    @classmethod
    def from_json(cls, scheme: str, doc: dict) -> "LawData":
        mats = [
            np.array(doc[m], dtype=float).reshape(np.array(doc[m]).shape or (1, 1)) for m in "ABCD"
        ]
        return cls(scheme, *mats, float(doc["period_s"]), float(doc["epsilon"]))


def law_data(params: Parameters, scheme: str) -> LawData:
    """The scheme's :class:`LawData`, from the laws file of ``params``, else from
    :class:`SchemeLaw` (and written there)."""
    path = _laws_path(params)
    doc = _read_json(path).get(scheme)
    if doc is not None:
        try:
            return LawData.from_json(scheme, doc)
        except (KeyError, TypeError, ValueError):
            pass
    from drake_systems.hinf_law import SchemeLaw

    data = LawData.of(SchemeLaw(scheme, params))
    update_json(path, {scheme: data.as_json()})
    return data


@dataclass(frozen=True)
class Prepared:
    """What a run needs before t = 0: the compiled module and its layout, the parameter vector
    ``q`` and the scheme's law (None for passive; :class:`LawData`, or the
    :class:`drake_systems.hinf_law.SchemeLaw` itself with ``compiled_law=False``)."""

    module: object
    layout: dict
    q: np.ndarray
    law: object

    def __iter__(self):  # (module, layout, law), as before the parameter vector
        return iter((self.module, self.layout, self.law))


def prepare(params: Parameters, scheme: str, compiled_law: bool = True) -> Prepared:
    """The compiled engine of ``params``' structure (or numba's cache of it), the parameter
    vector and the scheme's law: what a run needs before t = 0."""
    from analysis.errors import ConfigError

    if scheme not in FAST_SCHEMES:
        raise ConfigError(
            f"scheme {scheme!r} has no fast-engine law (fast: {', '.join(FAST_SCHEMES)}); "
            f"run it with --engine drake"
        )
    module, layout = run_kernels(params)
    q = parameter_vector(params, module, layout)
    if scheme == "passive":
        return Prepared(module, layout, q, None)
    if not compiled_law:
        from drake_systems.hinf_law import SchemeLaw

        return Prepared(module, layout, q, SchemeLaw(scheme, params))
    return Prepared(module, layout, q, law_data(params, scheme))


def _interval_rows(log_t: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Index into ``log_t`` where each interval (edges[k], edges[k+1]] starts; a log instant
    within 1e-9 s of an edge belongs to the interval that ends there (logged before the update)."""
    return np.searchsorted(log_t, edges + 1e-9, side="right")


def simulate_fast(
    params: Parameters,
    road_spec,
    scheme: str,
    duration_s: float,
    log_period_s: float = 1e-3,
    progress: Callable[[float, float], None] | None = None,
    rtol: float = DEFAULT_RTOL,
    atol: float = DEFAULT_ATOL,
    max_step_s: float | None = None,
    prepared=None,
    compiled_law: bool = True,
    rtol_scale: dict[str, float] | None = None,
) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], dict[str, float]]:
    """Run ``scheme`` on ``road_spec`` from static equilibrium for ``duration_s``.

    Returns (topic -> (t_s [N], values [N, n_signals]), the same topics as
    :func:`drake_systems.diagram.simulate`; integrator statistics: steps, rejected steps and
    derivative evaluations). ``progress(t_s, duration_s)`` is called about 100 times.
    ``prepared``: :func:`prepare`'s result for these parameters and scheme (else made here).
    ``max_step_s`` [s]: the integrator's largest step (default the Diagram's). ``compiled_law``:
    the law and the SYNC latches in the compiled loop (``run_sync``, 100 calls a run), else
    :meth:`SchemeLaw.compute` itself in Python at every SYNC (the reference the compiled law is
    tested against). ``rtol_scale``: rtol's scale per state (:func:`rtol_vector`; default
    :data:`RTOL_SCALE`, ``{}`` one rtol for every state).
    """
    from analysis.roads import road_profile
    from drake_systems.diagram import (
        DEFAULT_MAX_STEP_S,
        PASSIVE_COMMAND,
        RAW_NAMES,
        SIMULATED_TOPICS,
        bus_names,
        raw_to_bus,
    )
    from drake_systems.dynamics import plant_model

    if not (math.isfinite(duration_s) and duration_s > 0 and 0 < log_period_s <= duration_s):
        raise ValueError(
            f"need duration > 0 and a log period in (0, duration], got {duration_s!r}, "
            f"{log_period_s!r}"
        )
    if prepared is None:
        prepared = prepare(params, scheme, compiled_law)
    module, layout, law = prepared
    q = prepared.q if isinstance(prepared, Prepared) else parameter_vector(params, module, layout)
    if law is not None and compiled_law != isinstance(law, LawData):
        raise ValueError("prepared with the other compiled_law choice")
    period = law.period_s if law is not None else duration_s
    rtol_v = rtol_vector(rtol, rtol_scale)
    kernel = entry_point(module.advance_logged)
    n_x, n_out = layout["n_state"], layout["n_work"]
    names = bus_names()

    # Log instants as Drake's periodic publish computes them (offset 0, i * period).
    n_log = int(math.floor(duration_s / log_period_s + 1e-9)) + 1
    log_t = np.arange(n_log) * log_period_s
    n_sync = max(1, int(math.ceil(duration_s / period - 1e-9)))
    edges = np.minimum(np.arange(n_sync + 1) * period, duration_s)
    edges[-1] = duration_s
    starts = _interval_rows(log_t, edges)
    starts[0] = 1  # the t = 0 sample is the initial state, written below

    _, z, zd = road_profile(road_spec, duration_s + 0.1, ROAD_DT_S)
    road_z, road_zd = np.ascontiguousarray(z, dtype=float), np.ascontiguousarray(zd, dtype=float)
    x = np.ascontiguousarray(plant_model(params).equilibrium_state(), dtype=float)
    raw = np.empty((n_log, len(RAW_NAMES)))
    raw[0, :n_x] = x
    r0 = np.zeros(2)
    module.road_eval(0.0, ROAD_DT_S, road_z, road_zd, r0)
    raw[0, n_x : n_x + 2] = r0
    k_stage, xs, y, r, c, cs = (
        np.zeros((STAGE_ROWS, n_x)),
        np.zeros(n_x),
        np.zeros(n_out),
        np.zeros(2),
        np.zeros(3),
        np.zeros(3),
    )
    bus_out = np.zeros(2)  # compiled_stepper.MEASURED
    stats = np.zeros(3)
    h = 0.0
    h_max = float(max_step_s if max_step_s is not None else DEFAULT_MAX_STEP_S)

    first = np.zeros(1)  # the first accepted step size of the last call [s]

    def step(t0, t1, command, slope, j0, j1, restart=False):
        """One kernel call; ``restart``: a new SYNC period (a command step), started with the
        previous period's first accepted step size (as run_sync does)."""
        nonlocal h
        h0 = first[0] if restart and first[0] > 0.0 else h
        h = kernel(
            x,
            t0,
            t1,
            command,
            slope,
            q,
            log_t[j0:j1],
            raw,
            j0,
            ROAD_DT_S,
            road_z,
            road_zd,
            h0,
            rtol_v,
            atol,
            h_max,
            k_stage,
            xs,
            y,
            r,
            c,
            stats,
            cs,
            bus_out,
            first,
        )
        if not h > 0.0 or not np.isfinite(x).all():
            raise PalsError(
                f"the simulation diverged between t = {t0:.6f} s and {t1:.6f} s (fast engine: step "
                f"size underflow or a non-finite state): the parameters make the model unstable or "
                f"too stiff to integrate"
            )

    report_every = max(1, n_sync // 100)
    control = None
    if law is None:
        command = np.array(PASSIVE_COMMAND, dtype=float)
        raw[0, n_x + 2 :] = command
        # one call a progress slice (the integrator's state carries over: h)
        n_slices = 100 if progress is not None else 1
        cuts = np.minimum(np.arange(n_slices + 1) * (duration_s / n_slices), duration_s)
        cuts[-1] = duration_s
        rows = _interval_rows(log_t, cuts)
        rows[0] = 1
        for s in range(n_slices):
            step(float(cuts[s]), float(cuts[s + 1]), command, 0.0, int(rows[s]), int(rows[s + 1]))
            if progress is not None:
                progress(float(cuts[s + 1]), duration_s)
    elif compiled_law:
        raw[0, n_x + 2 :] = 0.0
        control = np.zeros((n_log, len(TOPICS_BY_NAME["/control"].signals)))
        la, lb, lc, ld = (
            np.ascontiguousarray(m, dtype=float) for m in (law.A, law.B, law.C, law.D)
        )
        xc, xn = np.zeros(law.nstates), np.zeros(law.nstates)
        latch = np.zeros(10)  # held/stored command, ramp start and rate, step sizes
        module.measure(
            x, r0, np.zeros(3), q, y, bus_out
        )  # the measurements of SYNC 0 (command zeros)
        run = entry_point(module.run_sync)
        starts_i = starts.astype(np.int64)
        n_chunks = 100 if progress is not None else 1
        bounds = np.unique(np.linspace(0, n_sync, n_chunks + 1).astype(np.int64))
        for k0, k1 in zip(bounds[:-1], bounds[1:]):
            done = run(
                int(k0),
                int(k1),
                x,
                q,
                edges,
                starts_i,
                log_t,
                raw,
                control,
                scheme == "position",
                period,
                la,
                lb,
                lc,
                ld,
                xc,
                xn,
                float(params.gearbox_ratio),
                float(law.epsilon),
                float(params.lss_stiffness_Nm_per_rad),
                latch,
                ROAD_DT_S,
                road_z,
                road_zd,
                rtol_v,
                atol,
                h_max,
                k_stage,
                xs,
                y,
                r,
                c,
                stats,
                cs,
                bus_out,
                np.zeros(2),
                np.zeros(3),
                np.zeros(3),
            )
            if done != k1:
                t0 = float(edges[done])
                raise PalsError(
                    f"the simulation diverged between t = {t0:.6f} s and "
                    f"{float(edges[done + 1]):.6f} s (fast engine: step size underflow or a "
                    f"non-finite state): the parameters make "
                    f"the model unstable or too stiff to integrate"
                )
            if progress is not None:
                progress(float(edges[k1]), duration_s)
    else:
        position = scheme == "position"
        raw[0, n_x + 2 :] = 0.0
        control_rows = np.zeros((n_log, len(TOPICS_BY_NAME["/control"].signals)))
        x_law = np.zeros(law.nstates)
        held = np.zeros(3)  # the command_latency hold: command of SYNC k-1 (zeros before SYNC 0)
        stored = np.zeros(3)  # the law's command state (SYNC k)
        ramp_held = np.zeros(2)  # [target of SYNC k-2, (target k-1 - target k-2) / T] (position)
        # the bus at t = 0 (the measurements of SYNC 0): command zeros
        module.measure(x, r0, held, q, y, bus_out)
        meas = np.zeros(2)
        for kk in range(n_sync):
            t0, t1 = float(edges[kk]), float(edges[kk + 1])
            meas[0], meas[1] = bus_out[0], bus_out[1]
            previous = stored
            x_law, new_command, new_control = law.compute(x_law, meas)
            # simultaneous updates at t_k read the pre-update values: the hold latches SYNC k-1's
            # command and ramp, the law stores SYNC k's
            held = previous
            if position:
                rate = (new_command[2] - previous[2]) / period
                ramp_now = ramp_held
                ramp_held = np.array([previous[2], rate])
                command = np.array([held[0], held[1], ramp_now[0]])
                slope = float(ramp_now[1])
            else:
                command, slope = held, 0.0
            stored = new_command
            j0, j1 = int(starts[kk]), int(starts[kk + 1])
            control_rows[j0:j1] = new_control
            step(t0, t1, np.ascontiguousarray(command, dtype=float), slope, j0, j1, restart=True)
            if progress is not None and (kk % report_every == report_every - 1 or kk == n_sync - 1):
                progress(t1, duration_s)
        control = control_rows

    raw_t = raw.T
    bus = raw_to_bus(params, raw_t)
    topics: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for name in SIMULATED_TOPICS:
        rows = [names.index(n) for n in TOPICS_BY_NAME[name].signal_names]
        topics[name] = (log_t.copy(), np.ascontiguousarray(bus[rows].T))
    if control is not None:
        topics["/control"] = (log_t.copy(), control)

    from drake_systems.diagram import check_kinematics_range

    check_kinematics_range(params, topics)
    st = {
        "steps": float(stats[0]),
        "rejected_steps": float(stats[1]),
        "derivative_evaluations": float(stats[2]),
    }
    return topics, st
