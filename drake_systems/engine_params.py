"""The fast engine's parameters at run time: one compiled module per model structure.

The generated engine reads every parameter from one vector ``q`` (float64): its first part, the
*base* values, is named by ``layout["q_names"]`` and filled here from a :class:`Parameters`
without pydrake (:func:`base_vector`); the rest are parameter-only subexpressions the generated
``derive(q)`` computes once per parameter set. Base names: ``field:NAME`` (a Parameters field),
``rig:ATTR`` / ``model:ATTR`` (a number the rig model derives from the fields: equilibrium,
free length, ...), ``poly:centre`` / ``poly:half_width`` (the kinematics polynomials' variable)
and ``kin:I:J`` / ``kin0:I`` / ``kout:I:J`` / ``kout0:I`` (the kinematics AffineSystems' matrices).

:func:`structure_key` names what the generated code depends on besides the values: the code
of the model, numba's and numpy's versions, which base values are exactly zero (a zero
parameter leaves its terms out of the Expressions, as the Diagram does) and the matrices'
sparsity. :func:`symbolic_view` is the generation side (pydrake).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib.util
import os
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

from analysis.parameters import Parameters


def cache_dir() -> Path:
    """Where generated modules and cached syntheses live: ``$PALS_CACHE_DIR``, default
    ``~/.cache/pals``."""
    return Path(os.environ.get("PALS_CACHE_DIR") or Path.home() / ".cache" / "pals")


def import_module_file(path: str, name: str):
    """Import the generated module at ``path`` as ``name`` (registered in ``sys.modules``:
    numba's cache loader imports the module by name)."""
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


#: The modules the engine is generated from (the model, the law, the translator)
#: Rows of the integrator's stage array ``k`` (the generated ``advance``): Dormand-Prince
#: 5(4)'s 6 stages and f at the new point
STAGE_ROWS = 7
MODEL_MODULES = (
    "backlash_df",
    "compiled_plant",
    "compiled_stepper",
    "diagram",
    "drive",
    "dynamics",
    "effects",
    "engine_aot",
    "engine_params",
    "fast_engine",
    "geometry",
    "hinf",
    "linear_model",
    "rig",
    "shaft",
    "symbolic_ops",
)
FIELD_NAMES = tuple(f.name for f in dataclasses.fields(Parameters))
#: Fields only the kinematics' fits read (their matrices are run-time values): never structure
FITTED_ONLY = ("field:linkage_curvature",)


def entry_point(dispatcher):
    """A compiled numba function's CPython wrapper for its one signature (C-contiguous float64
    arrays): skips the dispatcher's argument typing (~1 us a call); the dispatcher itself where
    that is not available (another numba, several signatures)."""
    try:
        (sig,) = dispatcher.signatures
        return dispatcher.overloads[sig].entry_point
    except (AttributeError, KeyError, ValueError):
        return dispatcher


def _is_number(value) -> bool:
    return isinstance(value, (float, np.floating)) and not isinstance(value, bool)


def kinematics_affine(params: Parameters) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(D, y0, mask) of the plant's kinematics AffineSystem with the command as an input, as
    :func:`drake_systems.dynamics.make_plant_systems` assembles it (numpy only; a test holds the
    two equal): [plant output (state, powers), road, command] -> [command, coefficients,
    features]. ``mask``: the entries the engine reads, D's nonzeros and every power column of
    the polynomial rows (a fitted coefficient that happens to be 0 is no structure)."""
    from drake_systems.dynamics import (
        DRIVE_COMMAND_NAMES,
        PLANT_STATE_NAMES,
        ROAD_NAMES,
        plant_model,
    )

    model = plant_model(params)
    d, y0 = model.rig.coefficient_matrix()
    drop = ("rocker_angle_rad", "wheel_height_m")  # carried by the features (dynamics)
    keep = [i for i, n in enumerate(model.rig.coefficient_names) if n not in drop]
    f, f0 = model.feature_matrix()
    n_x, n_pw, n_cmd = len(PLANT_STATE_NAMES), d.shape[1], len(DRIVE_COMMAND_NAMES)
    n_in = n_x + n_pw + len(ROAD_NAMES) + n_cmd
    pass_rows = np.zeros((n_cmd, n_in))
    pass_rows[:, n_in - n_cmd :] = np.eye(n_cmd)
    coef_rows = np.zeros((len(keep), n_in))
    coef_rows[:, n_x : n_x + n_pw] = d[keep]
    feat_rows = np.zeros((f.shape[0], n_in))
    feat_rows[:, : f.shape[1]] = f
    full = np.vstack([pass_rows, coef_rows, feat_rows])
    mask = full != 0
    mask[n_cmd : n_cmd + len(keep), n_x : n_x + n_pw] = True
    return full, np.concatenate([np.zeros(n_cmd), y0[keep], f0]), mask


def engine_matrices(params: Parameters) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The kinematics AffineSystems (D, y0, the entries read): the plant's, and the bus's
    ``KINEMATICS_OUTPUTS`` from the powers (polynomials: every entry)."""
    from drake_systems.dynamics import plant_model

    dk, yk = plant_model(params).rig.kinematics_matrix()
    return {"kin": kinematics_affine(params), "kout": (dk, yk, np.ones(dk.shape, dtype=bool))}


def base_values(params: Parameters) -> dict[str, float]:
    """Every base value of ``params`` by name (module docstring), numpy only."""
    from drake_systems.dynamics import plant_model

    model = plant_model(params)
    out = {f"field:{n}": float(getattr(params, n)) for n in FIELD_NAMES}
    for prefix, obj in (("model", model), ("rig", model.rig)):
        out.update({f"{prefix}:{a}": float(v) for a, v in vars(obj).items() if _is_number(v)})
    poly = model.rig.rocker_poly
    out["poly:centre"], out["poly:half_width"] = float(poly.centre), float(poly.half_width)
    for name, (d, y0, mask) in engine_matrices(params).items():
        out.update({f"{name}:{i}:{j}": float(d[i, j]) for i, j in zip(*np.nonzero(mask))})
        out.update({f"{name}0:{i}": float(v) for i, v in enumerate(y0)})
    return out


def base_vector(params: Parameters, q_names: Sequence[str], n_q: int) -> np.ndarray:
    """The engine's ``q`` with its base part filled (``derive(q)`` fills the rest)."""
    values = base_values(params)
    q = np.zeros(n_q)
    q[: len(q_names)] = [values[n] for n in q_names]
    return q


@functools.lru_cache(maxsize=1)
def code_key() -> str:
    """Hash of the model's code (``MODEL_MODULES``, the schema, the parameter table) and numba's
    and numpy's versions, once a process: what it generates is the code it runs. numba's version
    from its metadata: a warm start that runs the ahead-of-time build imports no numba."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        numba_version = version("numba")
    except PackageNotFoundError:
        numba_version = "none"
    h = hashlib.sha256()
    here = Path(__file__).resolve().parent
    for f in [here / f"{m}.py" for m in MODEL_MODULES] + [
        here.parent / "analysis" / n for n in ("schema.py", "parameters.py")
    ]:
        h.update(f.name.encode() + b"\0" + f.read_bytes())
    h.update(numba_version.encode() + np.__version__.encode())
    return h.hexdigest()


@functools.lru_cache(maxsize=64)
def structure_key(params: Parameters) -> str:
    """Hash of what the generated module depends on but the values (module docstring)."""
    from drake_systems.dynamics import plant_model

    h = hashlib.sha256(code_key().encode())
    model = plant_model(params)
    zero = sorted(
        n
        for n, v in base_values(params).items()
        if v == 0.0
        and ":" in n
        and n.split(":")[0] in ("field", "model", "rig")
        and n not in FITTED_ONLY
    )
    h.update(repr(zero).encode())
    h.update(repr(model.rig.coefficient_names).encode())
    for name, (d, y0, mask) in sorted(engine_matrices(params).items()):
        h.update(name.encode() + np.packbits(mask).tobytes() + repr(d.shape).encode())
    polys = [model.rig.rocker_poly, model.rig.strut_poly, *model.rig.coefficient_polys.values()]
    h.update(
        repr(
            [(p.centre, p.half_width) == (polys[0].centre, polys[0].half_width) for p in polys]
        ).encode()
    )
    return h.hexdigest()[:24]


class SymbolicParameters:
    """A :class:`Parameters` stand-in for generating the Expressions: each nonzero field reads as
    a pydrake Variable (a zero field as 0.0: its terms drop out, as in the Diagram); properties
    are computed from those; methods are the real parameters'. ``numeric`` (True while the rig
    model is built: its fits need numbers) reads the real values instead."""

    def __init__(self, params: Parameters):
        self._params = params
        self.numeric = True
        self.variables: dict[str, object] = {}  # base name -> Variable, in creation order

    def variable(self, name: str):
        import pydrake.symbolic as sym

        if name not in self.variables:
            self.variables[name] = sym.Variable(name)
        return self.variables[name]

    def __getattr__(self, name: str):
        params = self.__dict__["_params"]
        if name in FIELD_NAMES:
            value = getattr(params, name)
            if self.__dict__["numeric"] or value == 0:
                return value
            return self.variable(f"field:{name}")
        attr = getattr(type(params), name, None)
        if isinstance(attr, property):
            return attr.fget(self)
        return getattr(params, name)


class _Shared:
    """An Expression that compares equal to itself as a Python bool (identity) and otherwise
    computes as the Expression."""

    def __init__(self, expression):
        self.e = expression

    def __eq__(self, other):
        return other is self

    def __hash__(self):
        return id(self)

    def __add__(self, o):
        return self.e + o

    def __radd__(self, o):
        return o + self.e

    def __sub__(self, o):
        return self.e - o

    def __rsub__(self, o):
        return o - self.e

    def __mul__(self, o):
        return self.e * o

    def __rmul__(self, o):
        return o * self.e

    def __truediv__(self, o):
        return self.e / o

    def __rtruediv__(self, o):
        return o / self.e

    def __neg__(self):
        return -self.e


def symbolic_view(params: Parameters):
    """(view, model): a :class:`SymbolicParameters` and the :class:`dynamics.PlantModel` that
    ``dynamics.plant_model(view)`` returns, whose derived numbers are Variables too."""
    import pydrake.symbolic as sym

    from drake_systems.dynamics import plant_model
    from drake_systems.rig import Poly1D

    view = SymbolicParameters(params)
    model = plant_model(view)  # built numerically (the fits), cached under the view
    # the polynomials' variable: rig.powers asserts the polynomials share it (pydrake gives no
    # truth value of a Formula, so they share one _Shared)
    centre = _Shared(sym.Expression(view.variable("poly:centre")))
    half_width = _Shared(sym.Expression(view.variable("poly:half_width")))
    for prefix, obj in (("model", model), ("rig", model.rig)):
        for attr, value in list(vars(obj).items()):
            if _is_number(value) and value != 0.0:
                setattr(obj, attr, view.variable(f"{prefix}:{attr}"))
            elif isinstance(value, Poly1D):
                value.centre, value.half_width = centre, half_width
            elif isinstance(value, dict):
                for poly in value.values():
                    if isinstance(poly, Poly1D):
                        poly.centre, poly.half_width = centre, half_width
    view.numeric = False
    return view, model
