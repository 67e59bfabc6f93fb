"""The replay's kernel: generated from the Diagram's plant Expressions, parameters at run time.

:func:`replay_source` translates the plant's rows of z_s, theta_LW, their rates, the backlash key,
theta_LSS and omega_LSS (``dynamics.PLANT_STATE_NAMES``), with the state i_q an input (T_em = K_e
i_q: the electrical loop cut), at a symbolic view of the parameters in which every candidate
effect's coefficient is a Variable, at any value (zero too): one compiled module serves every
parameter set, effect combination and linkage curvature. The Diagram's kinematics AffineSystem
rows are Horner sums of a matrix filled at run time (:class:`ReplayVectors`: the curvature's
kinematics and the coefficient fits), 4 rows a vector (``horner``); an effect's tanh is
evaluated only when its coefficient is not 0. The module (derivative and RK4 loop) is written to
the cache directory and indexed: a warm start needs no pydrake. Measurements:
docs/residual-speed.md, "One replay kernel".
"""

from __future__ import annotations

import copy
import functools
import hashlib
import importlib.util
import json
import logging
from pathlib import Path

import numpy as np

from analysis.errors import ConfigError
from analysis.parameters import Parameters
from drake_systems.engine_params import cache_dir, import_module_file

log = logging.getLogger(__name__)

#: Fields read as run-time parameters even at 0 (the candidate effects, the refinement, and the
#: Diagram's other force terms): the stand-in value only makes the generation keep their terms.
RUNTIME_FIELDS = {
    "rail_friction_N": 1.0,
    "suspension_friction_N": 1.0,
    "plate_friction_coefficient": 0.1,
    "strut_damping_asymmetry": 0.1,
    "strut_progressive_stiffness_N_per_m3": 1.0,
    "hss_friction_Nm": 0.01,
    "hss_viscous_Nms_per_rad": 1e-4,
    "gearbox_coulomb_friction_Nm": 1.0,
    "gearbox_load_friction_coefficient": 0.01,
}
#: tanh(v / v0) of an effect evaluated only when its coefficient is not 0: smoothing speed ->
#: coefficient (each use is a product with the coefficient; checked at generation)
GUARDED = {
    "rail_friction_speed_m_s": "rail_friction_N",
    "suspension_friction_speed_m_s": "suspension_friction_N",
    "plate_friction_speed_m_s": "plate_friction_coefficient",
    "strut_damping_asymmetry_speed_m_s": "strut_damping_asymmetry",
}
#: The replay's states (``replay.STATE_NAMES``) as plant states, and their names in the code
REPLAY_STATES = (
    ("z_s", "s0"),
    ("theta_lw", "s1"),
    ("zdot_s", "s2"),
    ("thetadot_lw", "s3"),
    ("backlash_angle", "s4"),
    ("theta_lss", "s5"),
    ("omega_lss", "s6"),
)


def _structure_params(params: Parameters) -> Parameters:
    return params.with_overrides(
        {n: v for n, v in RUNTIME_FIELDS.items() if getattr(params, n) == 0.0}
    )


@functools.lru_cache(maxsize=1)
def _code_key() -> str:
    """The model's code (the fast engine's ``engine_params.code_key``), this file and the
    polynomials' intrinsic (``horner.py``)."""
    from drake_systems.engine_params import code_key

    here = Path(__file__)
    own = here.read_bytes() + (here.parent / "horner.py").read_bytes()
    return hashlib.sha256(code_key().encode() + own).hexdigest()


@functools.lru_cache(maxsize=256)
def structure_key(params: Parameters) -> str:
    """What the generated module depends on but the values: the model's code and which fields
    other than ``RUNTIME_FIELDS`` are exactly 0."""
    from drake_systems.engine_params import FIELD_NAMES, FITTED_ONLY

    zero = sorted(
        n
        for n in FIELD_NAMES
        if n not in RUNTIME_FIELDS and f"field:{n}" not in FITTED_ONLY and getattr(params, n) == 0
    )
    return hashlib.sha256((_code_key() + repr(zero)).encode()).hexdigest()[:24]


_NJIT = '\n\n@numba.njit(cache=True, fastmath={{"contract"}}, error_model="numpy"{extra})\n'


def _renamed(lines: list[str], prefix: str, indent: str = "") -> list[str]:
    """Translator lines with their temporaries ``tN`` renamed ``<prefix>tN`` (one function
    holds several translations)."""
    import re

    return [indent + re.sub(r"\bt(\d+)\b", prefix + r"t\1", line) for line in lines]


def replay_source(params: Parameters) -> tuple[str, dict]:
    """(module source, layout) of the replay kernel for ``params``' structure: ``derive(q)``,
    ``deriv(s0..s6, z_r, zd_r, iq, q, C)`` (the 7 derivatives), ``replay_core``."""
    import pydrake.symbolic as sym

    from drake_systems.compiled_plant import FAST_FUNCTIONS, TANH_SOURCE, Hoisted, translate
    from drake_systems.dynamics import (
        PLANT_FEATURES,
        PLANT_STATE_NAMES,
        plant_coefficient_names,
        plant_model,
        plant_system_input_names,
    )
    from drake_systems.engine_params import symbolic_view
    from drake_systems.horner import padded_columns
    from drake_systems.symbolic_ops import SYMBOLIC_OPS, expression_vector, fold_constants

    p_struct = _structure_params(params)
    view, model = symbolic_view(p_struct)
    guards: dict[str, tuple] = {}  # tanh argument text -> (Variable, argument, coefficient)

    def tanh(arg):
        arg = sym.Expression(arg) if isinstance(arg, sym.Variable) else arg
        if isinstance(arg, sym.Expression):
            names = {v.get_name() for v in arg.GetVariables()}
            for speed, coefficient in GUARDED.items():
                if f"field:{speed}" in names:
                    key = arg.to_string()
                    if key not in guards:
                        g = sym.Variable(f"guarded_tanh_{len(guards)}")
                        guards[key] = (g, arg, view.variable(f"field:{coefficient}"))
                    return guards[key][0]
        return sym.tanh(arg)

    ops = copy.copy(SYMBOLIC_OPS)
    ops.tanh = tanh
    # the wiring of dynamics.plant_expressions at the view (compiled_stepper.symbolic_plant)
    head = plant_system_input_names(view, None)
    x = [sym.Variable(n) for n in PLANT_STATE_NAMES]
    u = [sym.Variable(n) for n in head]
    v = dict(zip(head, u))
    coef = {n: v[n] for n in plant_coefficient_names(view)}
    kin = [0.0, coef["beta1_rad_per_rad"], 0.0, 0.0, 0.0]
    cmd = [v[n] for n in head[:3]]
    ev = plant_model(view).evaluate(x, [0.0, 0.0] + cmd, ops, kin=kin, coef=coef)
    rows = [PLANT_STATE_NAMES.index(n) for n, _ in REPLAY_STATES]
    dynamics = [fold_constants(e) for e in expression_vector(ev["derivatives"])[rows]]
    # each guarded tanh vanishes with its coefficient: skipping it at 0 changes no value
    for g, _, c in guards.values():
        for e in dynamics:
            left = e.Substitute(c, 0.0).GetVariables()
            assert all(w.get_id() != g.get_id() for w in left), f"{g} is not a product with {c}"

    # inputs the rows read: coefficients (polynomials in x) and features (+ state, road terms)
    used = {w.get_id() for e in dynamics for w in e.GetVariables()}
    for g, arg, _ in list(guards.values()):
        if g.get_id() in used:
            used |= {w.get_id() for w in arg.GetVariables()}
    rig = model.rig
    coefficient_rows = [n for n in plant_coefficient_names(view) if v[n].get_id() in used]
    coefficient_rows = [n for n in coefficient_rows if n not in PLANT_FEATURES]
    feature_rows = [n for n in PLANT_FEATURES if v[n].get_id() in used]
    assert not any(v[n].get_id() in used for n in head[:3]), "the command reaches the replay"
    f, _ = plant_model(p_struct).feature_matrix()  # numbers: the mask of its state terms
    n_x, n_pw = len(PLANT_STATE_NAMES), rig.n_powers
    state_name = dict(REPLAY_STATES)
    columns = []  # (feature index, column, code name) of the features' state and road terms
    for fi in [PLANT_FEATURES.index(n) for n in feature_rows]:
        for j in np.flatnonzero(f[fi]):
            if j < n_x:
                columns.append((int(fi), int(j), state_name[PLANT_STATE_NAMES[j]]))
            elif j >= n_x + n_pw:
                columns.append((int(fi), int(j), ("z_r", "zd_r")[j - n_x - n_pw]))

    for name in ("wishbone_length_m", "gearbox_ratio"):  # the outputs read them
        view.variable(f"field:{name}")
    view.variable("rig:wheel_z0_m")
    q_names = list(view.variables)
    index = {n: i for i, n in enumerate(q_names)}
    hoist = Hoisted([(w, index[n]) for n, w in view.variables.items()])
    names = [(x[PLANT_STATE_NAMES.index(n)], c) for n, c in REPLAY_STATES]
    names.append((x[PLANT_STATE_NAMES.index("iq")], "iq"))
    names += [(v[n], f"c{k}") for k, n in enumerate(coefficient_rows)]
    names += [(v[n], f"f{k}") for k, n in enumerate(feature_rows)]
    names += [(g, f"g{k}") for k, (g, _, _) in enumerate(guards.values())]

    x_lines = translate([rig.rocker_poly.x(x[1])], names, ["xx"], hoist)
    body = _renamed(x_lines, "x")
    n_poly = len(coefficient_rows) + len(feature_rows)
    acc = [f"c{k}" for k in range(len(coefficient_rows))] + [
        f"f{k}" for k in range(len(feature_rows))
    ]
    # every polynomial row at once, Horner over C (columns: the polynomials, rows: the
    # coefficients of 1, x^1 .. x^n) 4 columns at a time (drake_systems.horner)
    n_cols = padded_columns(n_poly)
    body += ["    H = _horner(C, xx)"]
    body += [f"    {a} = H[{k}]" for k, a in enumerate(acc)]
    n_q = None  # the feature columns' entries follow derive()'s values in q
    col_lines = []
    for k, (fi, j, code) in enumerate(columns):
        col_lines.append((feature_rows.index(PLANT_FEATURES[fi]), k, code))
    for k, (g, arg, c) in enumerate(guards.values()):
        if g.get_id() not in used:  # a signal's (the wheel's exact trig), not a derivative's
            continue
        lines = translate([sym.tanh(arg)], names, [f"g{k}"], hoist, FAST_FUNCTIONS)
        body += [f"    if {hoist.expr(sym.Expression(c))} != 0.0:"]
        body += _renamed(lines, f"g{k}", "    ")
        body += ["    else:", f"        g{k} = 0.0"]
    dyn_lines = translate(
        dynamics, names, [f"d{i}" for i in range(len(rows))], hoist, FAST_FUNCTIONS
    )
    n_q = hoist.n_q
    feature_body = []
    for r, k, code in col_lines:
        feature_body.append(f"    f{r} = f{r} + q[{n_q + k}] * {code}")
    body = body + feature_body + _renamed(dyn_lines, "d")
    body.append("    return " + ", ".join(f"d{i}" for i in range(len(rows))))
    q_tuple = ", ".join(f"qa[{i}]" for i in range(n_q + len(columns)))
    src = (
        '"""Generated by drake_systems.replay_codegen (do not edit): the replay\'s derivative\n'
        'from the Diagram\'s plant Expressions and its RK4 loop, every parameter read from q."""\n'
        "import math\n\nimport numba\nimport numpy as np\n\n"
        "from drake_systems.horner import horner\n\n"
        f"_horner = horner({n_pw + 1}, {n_cols})\n"
        + hoist.source()
        + _NJIT.format(extra=', inline="always"')
        + TANH_SOURCE
        + _NJIT.format(extra=', inline="always"')
        + "def deriv(s0, s1, s2, s3, s4, s5, s6, z_r, zd_r, iq, q, C):\n"
        + "\n".join(body)
        + "\n"
        + _NJIT.format(extra=", nogil=True")
        + "def replay_core(dt, n_sub, z_r, iq, x0, qa, C, out, states):\n"
        + f"    q = ({q_tuple},)\n"
        + _RK4.format(
            lw=index["field:wishbone_length_m"],
            zw0=index["rig:wheel_z0_m"],
            gr=index["field:gearbox_ratio"],
        )
        + _RHS.replace("QTUPLE", q_tuple)
    )
    layout = {
        "q_names": q_names,
        "n_q": n_q,
        "coefficient_rows": coefficient_rows,
        "feature_rows": feature_rows,
        "feature_columns": [[fi, j] for fi, j, _ in columns],
        "n_powers": n_pw,
        "n_poly": n_poly,
        "n_columns": n_cols,
        "guards": sum(g.get_id() in used for g, _, _ in guards.values()),
    }
    return src, layout


# Classic RK4 on the generated deriv, the state in scalars and q a tuple (held in registers), its
# four stages one loop with one call (numba compiles an inlined call once per call site: five
# sites took 20 s to compile, one 4 s); inputs linear in each sample interval, outputs and states
# at the samples, the rest NaN once the state leaves the model's range.
_RK4 = """    n = z_r.shape[0]
    lw, zw0, gr = q[{lw}], q[{zw0}], q[{gr}]
    s0, s1, s2, s3, s4, s5, s6 = x0[0], x0[1], x0[2], x0[3], x0[4], x0[5], x0[6]
    h = dt / n_sub
    a = 0.5 * h
    b = h / 6.0
    done = False
    for i in range(n):
        j = i if i < n - 1 else n - 2
        zd = (z_r[j + 1] - z_r[j]) / dt
        di = (iq[j + 1] - iq[j]) / dt
        for sub in range(n_sub):
            tau = sub * h
            za, ia = z_r[i] + zd * tau, iq[i] + di * tau
            zm, im = za + zd * 0.5 * h, ia + di * 0.5 * h
            ze, ie = za + zd * h, ia + di * h
            x0_, x1_, x2_, x3_, x4_, x5_, x6_ = s0, s1, s2, s3, s4, s5, s6
            e0 = e1 = e2 = e3 = e4 = e5 = e6 = 0.0
            for st in range(4):
                if st == 0:
                    zs, i_s, w, c = (z_r[i], iq[i], 1.0, a) if sub == 0 else (za, ia, 1.0, a)
                elif st == 1:
                    zs, i_s, w, c = zm, im, 2.0, a
                elif st == 2:
                    zs, i_s, w, c = zm, im, 2.0, h
                else:
                    zs, i_s, w, c = ze, ie, 1.0, 0.0
                k = deriv(x0_, x1_, x2_, x3_, x4_, x5_, x6_, zs, zd, i_s, q, C)
                if st == 0 and sub == 0:
                    out[i, 0] = k[2]
                    out[i, 1] = lw * math.sin(s1) - zw0
                    out[i, 2] = gr * s6
                    out[i, 3] = s5
                    states[i, 0] = s0
                    states[i, 1] = s1
                    states[i, 2] = s2
                    states[i, 3] = s3
                    states[i, 4] = s4
                    states[i, 5] = s5
                    states[i, 6] = s6
                    if i == n - 1:
                        done = True
                        break
                    if not (abs(s1) < 1.0 and abs(s2) < 100.0):  # diverged: the rest NaN
                        for r in range(i + 1, n):
                            for m in range(4):
                                out[r, m] = np.nan
                        done = True
                        break
                # k1 + 2 k2 + 2 k3 + k4, summed left to right as written out
                if st == 0:
                    e0, e1, e2, e3, e4, e5, e6 = k[0], k[1], k[2], k[3], k[4], k[5], k[6]
                else:
                    e0 += w * k[0]
                    e1 += w * k[1]
                    e2 += w * k[2]
                    e3 += w * k[3]
                    e4 += w * k[4]
                    e5 += w * k[5]
                    e6 += w * k[6]
                x0_, x1_, x2_ = s0 + c * k[0], s1 + c * k[1], s2 + c * k[2]
                x3_, x4_, x5_, x6_ = s3 + c * k[3], s4 + c * k[4], s5 + c * k[5], s6 + c * k[6]
            if done:
                break
            s0 += b * e0
            s1 += b * e1
            s2 += b * e2
            s3 += b * e3
            s4 += b * e4
            s5 += b * e5
            s6 += b * e6
        if done:
            break
    return out
"""

_RHS = '''

@numba.njit(cache=True, fastmath={"contract"}, error_model="numpy")
def rhs(x, z_r, zd_r, iq, qa, C, dx):
    """dx/dt at one point into ``dx`` (tests)."""
    q = (QTUPLE,)
    d = deriv(x[0], x[1], x[2], x[3], x[4], x[5], x[6], z_r, zd_r, iq, q, C)
    for m in range(7):
        dx[m] = d[m]
'''


class ReplayVectors:
    """The generated kernel's run-time numbers for parameter sets of one geometry: the vector
    ``q`` (``layout["q_names"]``, ``derive``'s values, the features' state terms) and the matrix
    ``C`` of the kinematics AffineSystem's polynomial rows, numpy only. The rig model's
    kinematics of a linkage curvature and its fits of the theta-only coefficients are redone
    only when what they depend on changes (the curvature; masses, rocker inertia, the strut's
    free length): the same numbers as ``RigModel(p)``'s."""

    def __init__(self, base: Parameters, layout: dict, derive):
        from drake_systems.rig import RigModel

        self.layout = layout
        self.derive = derive
        # the geometry's four-bar; every effect on, so that every coefficient is fitted
        self.rig = RigModel(_structure_params(base).with_overrides({"linkage_curvature": 1.0}))
        self.geometry = _geometry_key(base)
        self._fits: dict[tuple, tuple] = {}
        self._curved: dict[float, tuple] = {}  # curvature -> (rocker, strut) polynomials
        self.n_base = len(layout["q_names"])

    def rig_for(self, p: Parameters):
        """(rig, coefficient polynomials) of ``p`` (cached by what the fits depend on)."""
        from drake_systems.geometry import Geometry
        from drake_systems.rig import CurvedLinkage

        rig = copy.copy(self.rig)
        rig.p = p
        rig.strut_free_length_m = Geometry(p).strut_free_length_m()
        rig.tyre_precompression_m = (
            (p.sprung_mass_kg + p.unsprung_mass_kg) * p.gravity_m_s2 / p.tyre_stiffness_N_per_m
        )
        c = p.linkage_curvature
        if c != 1.0:  # as RigModel.__init__: the curved linkage from the four-bar's polynomials
            four_bar = self.rig
            rig.curvature = CurvedLinkage.of(
                p, four_bar.rocker_poly, four_bar.strut_poly, rig.strut_free_length_m
            )
            if c not in self._curved:
                if len(self._curved) > 64:
                    self._curved.clear()
                self._curved[c] = rig.curvature.polynomials(p)
            rig.rocker_poly, rig.strut_poly = self._curved[c]
            rig.strut_length_eq_m = float(rig.strut_poly.value(p.wishbone_angle_eq_rad))
        key = (
            p.sprung_mass_kg,
            p.unsprung_mass_kg,
            p.rocker_inertia_kgm2,
            rig.strut_free_length_m,
            c,
        )
        if key not in self._fits:
            if len(self._fits) > 64:
                self._fits.clear()
            self._fits[key] = self._fit(rig)
        rig.coefficient_polys = self._fits[key]
        return rig

    def _fit(self, rig) -> dict:
        """The coefficient polynomials as ``RigModel`` fits them (``Poly1D``: a Chebyshev fit on
        the same nodes, in the power basis), the functions evaluated once for all of them and
        fitted by one least-squares solve per degree (the same fits to rounding)."""
        from types import SimpleNamespace

        from numpy.polynomial import chebyshev

        polys = self.rig.coefficient_polys
        first = next(iter(polys.values()))
        n_nodes = 200  # Poly1D's
        xs = np.cos(np.pi * (np.arange(n_nodes) + 0.5) / n_nodes)
        values = rig.exact_coefficients(first.centre + first.half_width * xs)
        out = {}
        for degree in sorted({len(c.coef) - 1 for c in polys.values()}):
            names = [n for n, c in polys.items() if len(c.coef) - 1 == degree]
            assert all(
                (polys[n].centre, polys[n].half_width) == (first.centre, first.half_width)
                for n in names
            )
            cheb = chebyshev.chebfit(xs, np.stack([values[n] for n in names], axis=1), degree)
            coef = _cheb_to_power(degree) @ cheb
            out.update({n: SimpleNamespace(coef=coef[:, k]) for k, n in enumerate(names)})
        return out

    def vectors(self, p: Parameters) -> tuple[np.ndarray, np.ndarray]:
        """(q, C) for ``p`` (its geometry that of the base parameters)."""
        from drake_systems.dynamics import PLANT_FEATURES, PlantModel

        if _geometry_key(p) != self.geometry:
            raise ValueError("a replay keeps the geometry of its base parameters")
        lay = self.layout
        rig = self.rig_for(p)
        plant = PlantModel.__new__(PlantModel)  # the feature rows of this rig (no new fits)
        plant.params, plant.rig = p, rig
        f, f0 = plant.feature_matrix()
        columns = lay["feature_columns"]
        q = np.zeros(lay["n_q"] + len(columns))
        poly = rig.rocker_poly
        for i, name in enumerate(lay["q_names"]):
            kind, _, attr = name.partition(":")
            if kind == "field":
                q[i] = getattr(p, attr)
            elif kind == "rig":
                q[i] = getattr(rig, attr)
            elif kind == "poly":
                q[i] = poly.centre if attr == "centre" else poly.half_width
            else:
                raise KeyError(f"no run-time value for {name!r}")
        with np.errstate(all="ignore"):
            self.derive(q)
        n_x = f.shape[1] - lay["n_powers"] - 2
        for k, (fi, j) in enumerate(columns):
            q[lay["n_q"] + k] = f[fi, j]
        kept = np.zeros(f.shape, dtype=bool)
        kept[:, n_x : n_x + lay["n_powers"]] = True
        for fi, j in columns:
            kept[fi, j] = True
        rows = [PLANT_FEATURES.index(n) for n in lay["feature_rows"]]
        if np.any(f[rows][~kept[rows]]):
            raise ValueError("a feature term the generated kernel does not have")
        n_pw = lay["n_powers"]
        C = np.zeros((lay["n_columns"], n_pw + 1))  # zero columns pad to the vectors' 4
        for r, name in enumerate(lay["coefficient_rows"]):
            c = rig.coefficient_polys[name].coef
            C[r, : len(c)] = c
        for r, fi in enumerate(rows):
            C[len(lay["coefficient_rows"]) + r, 0] = f0[fi]
            C[len(lay["coefficient_rows"]) + r, 1:] = f[fi, n_x : n_x + n_pw]
        return q, np.ascontiguousarray(C.T)


_CHEB: dict[int, np.ndarray] = {}


def _cheb_to_power(degree: int) -> np.ndarray:
    """The matrix of ``chebyshev.cheb2poly`` (power-basis coefficients of T_0 .. T_degree)."""
    if degree not in _CHEB:
        from numpy.polynomial import chebyshev

        m = np.zeros((degree + 1, degree + 1))
        for k in range(degree + 1):
            c = chebyshev.cheb2poly(np.eye(degree + 1)[k])
            m[: len(c), k] = c
        _CHEB[degree] = m
    return _CHEB[degree]


def _geometry_key(p: Parameters) -> tuple:
    from drake_systems.replay import geometry_key

    return geometry_key(p)


def _index_path(params: Parameters) -> Path:
    return cache_dir() / f"replay_index_{structure_key(params)}.json"


_MODULES: dict[str, tuple] = {}


def replay_module(params: Parameters):
    """(module, layout) of :func:`replay_source` for ``params``' structure: the indexed file
    (no pydrake), else generated from the Expressions (pydrake), written and indexed; compiled
    (or loaded from numba's cache) once a process."""
    key = structure_key(params)
    if key in _MODULES:
        return _MODULES[key]
    path = _index_path(params)
    module = layout = None
    try:
        entry = json.loads(path.read_text())
        module, layout = import_module_file(entry["path"], entry["name"]), entry["layout"]
    except (OSError, ValueError, KeyError, ImportError, SyntaxError):
        pass
    if module is None:
        from drake_systems.compiled_plant import load_generated
        from drake_systems.fast_engine import update_json

        src, layout = replay_source(params)
        module = load_generated(src, "replay")
        update_json(path, {"path": module.__file__, "name": module.__name__, "layout": layout})
    from drake_systems.fast_engine import init_numba_target

    init_numba_target()
    n = layout["n_q"] + len(layout["feature_columns"])
    C = np.zeros((layout["n_powers"] + 1, layout["n_columns"]))
    z = np.zeros(3)
    module.replay_core(
        0.005, 1, z, z, np.zeros(7), np.ones(n), C, np.zeros((3, 4)), np.zeros((3, 7))
    )
    _MODULES[key] = (module, layout)
    return module, layout


def available(params: Parameters) -> bool:
    """Whether the generated kernel can serve (indexed, or pydrake to generate it)."""
    if structure_key(params) in _MODULES or _index_path(params).is_file():
        return True
    try:
        return importlib.util.find_spec("pydrake") is not None
    except (ImportError, ValueError):  # an import system that refuses it
        return False


class GeneratedKernel:
    """The generated replay for one geometry and structure (:meth:`run`)."""

    def __init__(self, base: Parameters):
        module, layout = replay_module(base)
        self.structure = structure_key(base)
        self.core = module.replay_core
        self.rhs = module.rhs
        self.vectors = ReplayVectors(base, layout, module.derive).vectors

    def serves(self, p: Parameters) -> bool:
        """Whether ``p`` has this module's structure (no other field exactly 0)."""
        return structure_key(p) == self.structure

    def run(self, p: Parameters, dt_s: float, n_sub: int, z_r, iq, x0, out, states):
        """RK4 of ``n_sub`` steps a sample interval of ``dt_s`` [s]; outputs into ``out`` [N, 4]
        and states into ``states`` [N, 7] (``replay.OUTPUT_NAMES``, ``replay.STATE_NAMES``)."""
        if not self.serves(p):
            raise ValueError("a parameter set of another structure (a new zero field)")
        q, C = self.vectors(p)
        return self.core(dt_s, n_sub, z_r, iq, x0, q, C, out, states)


def kernel_for(base: Parameters) -> GeneratedKernel:
    """The generated kernel for ``base``' structure; ConfigError (one line) where it cannot be
    had: not indexed in the cache directory and no pydrake to generate it."""
    if not available(base):
        raise ConfigError(
            "the replay's kernel is generated once from the Drake model: none in "
            f"{cache_dir()} for this model and no pydrake to generate it (pip install drake)"
        )
    return GeneratedKernel(base)
