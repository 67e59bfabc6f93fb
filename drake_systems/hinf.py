"""H-infinity synthesis of Section IV.A: generalized plant (Fig. 10), weights, verified design.

:func:`design` returns a :class:`HinfDesign` (the continuous controller u = K y in physical
units, y = [suspension deflection (m), sprung acceleration (m/s^2)], u = rocker torque (N*m,
torque scheme) or dl_TOR (m, position scheme)) through an on-disk cache;
:meth:`HinfDesign.discrete` gives its Tustin discretization. Synthesis by our two-Riccati gamma
iteration (SLICOT SB10AD as a cross-check, in a subprocess with a timeout); every controller is
closed around the generalized plant by our own interconnection and its norm measured by a
frequency sweep. The run-time law is :mod:`drake_systems.hinf_law`.

The weights of eq. (23)-(24), the changes made to them and why, and the measured gains and
norms: docs/control.md. numpy / scipy / python-control only (no pydrake).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import pickle
import subprocess
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

import control
import numpy as np
import scipy.linalg

from analysis.parameters import Parameters
from drake_systems import linear_model
from drake_systems.engine_params import cache_dir

log = logging.getLogger(__name__)

TWO_PI = 2.0 * math.pi
BAND_FREQUENCIES_HZ = (0.1, 0.5, 2.0, 5.0, 20.0)
CACHE_VERSION = 3  # 2: W_eff defaults changed (band-pass weights); 3: W_eff gain per scheme


# --------------------------------------------------------------------------------------------
# weights and generalized plant
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Weights:
    """Gains [SI] and corner frequencies [Hz] of eq. (23)-(24) plus the documented additions."""

    acc_gain_per_m_s2: float = 1.0 / 3.0
    acc_corner_hz: float = 20.0
    tyre_gain_per_m: float = 1.0 / 0.003
    tyre_corner_hz: float = 10.0
    effort_gain_per_Nm: float = 1.0 / 350.0  #: eq. (24)'s 1/350, per N*m of rocker torque T_RC
    effort_zero_hz: float = 8.0  #: eq. (24): 3 Hz (change 2, docs/control.md)
    effort_pole_hz: float = 100.0
    effort_order: int = 3  #: power of the factor (eq. 24: 2; change 2)
    #: position scheme: factor on 1/350 per N*m; 8 = beta1/beta2 makes it 1/350 per newton of the
    #: linear equivalent actuator force F_RC = k_LSS_eq dl_TOR (change 3, docs/control.md)
    effort_gain_scale: float = 8.0
    #: torque scheme: factor on 1/350 per N*m of its own manipulated variable T_RC (1: as printed)
    torque_effort_gain_scale: float = 1.0
    effort_lowfreq_hz: float = 1.0  #: added low-frequency factor's corner (0: off; change 1)
    effort_lowfreq_ratio: float = 30.0  #: its DC gain (s + 2 pi f)/(s + 2 pi f / ratio)
    effort_lowfreq_order: int = 2  #: power of that factor (change 1: squared)
    road_velocity_m_s: float = 0.25
    deflection_noise_m: float = 0.01
    acceleration_noise_m_s2: float = 0.5
    noise_corner_hz: float = 5.0
    noise_floor_hz: float = 500.0  #: zero of the noise weights: HF floor k*5/500 (D21 regular)

    @classmethod
    def paper(cls) -> "Weights":
        """Eq. (23)-(24) as printed (W_eff on the rocker torque, 1/(N*m)), only the noise floor
        added."""
        return cls(
            effort_zero_hz=3.0,
            effort_order=2,
            effort_gain_scale=1.0,
            torque_effort_gain_scale=1.0,
            effort_lowfreq_hz=0.0,
        )

    def effort_scale(self, scheme: str) -> float:
        """The factor on 1/350 per N*m of rocker torque for ``scheme`` (torque|position)."""
        return self.torque_effort_gain_scale if scheme == "torque" else self.effort_gain_scale

    def _lowfreq(self, s):
        if self.effort_lowfreq_hz <= 0:
            return 1
        w = TWO_PI * self.effort_lowfreq_hz
        factor = (s + w) / (s + w / self.effort_lowfreq_ratio)
        return factor ** int(self.effort_lowfreq_order)

    def tf(self, scheme: str = "position") -> dict[str, control.TransferFunction]:
        """The weights as transfer functions; W_eff [1/(N*m) of T_RC] with ``scheme``'s gain."""
        s = control.tf("s")
        lp = lambda f: 1 / (s / (TWO_PI * f) + 1)  # noqa: E731
        eff = (s / (TWO_PI * self.effort_zero_hz) + 1) / (s / (TWO_PI * self.effort_pole_hz) + 1)
        floor = s / (TWO_PI * self.noise_floor_hz) + 1
        return {
            "W_Acc": self.acc_gain_per_m_s2 * lp(self.acc_corner_hz),
            "W_TD": self.tyre_gain_per_m * lp(self.tyre_corner_hz),
            "W_eff": self.effort_gain_per_Nm
            * self.effort_scale(scheme)
            * eff ** int(self.effort_order)
            * self._lowfreq(s),
            "W_d2": self.deflection_noise_m * floor * lp(self.noise_corner_hz),
            "W_d3": self.acceleration_noise_m_s2 * floor * lp(self.noise_corner_hz),
        }


#: Weights used by the schemes (default: the paper's, with the noise floor).
DEFAULT_WEIGHTS = Weights()


def _ss(sys, inp: str, out: str) -> control.StateSpace:
    s = control.ss(sys)
    return control.ss(s.A, s.B, s.C, s.D, inputs=[inp], outputs=[out])


@dataclass(frozen=True)
class PlantScaling:
    """Physical = scaled * factor, for the controller's input and output channels."""

    u_per_unit: float  #: N*m (torque) or m (position) per scaled control unit
    y1_per_unit_m: float = 1e-3  #: y1 synthesized in mm
    y2_per_unit_m_s2: float = 1.0


def effort_unit_factor(scheme: str, p: Parameters) -> float:
    """Rocker torque per unit of the scheme's control input: 1 (torque) or k_LSS*beta1/beta2
    [N*m/m] (position)."""
    if scheme == "torque":
        return 1.0
    if scheme == "position":
        return linear_model.Equivalents.from_parameters(p).torque_per_dl_tor_Nm_per_m
    raise ValueError(f"unknown control scheme {scheme!r} (torque|position)")


def generalized_plant(
    scheme: str, p: Parameters | None = None, weights: Weights = DEFAULT_WEIGHTS
) -> tuple[control.StateSpace, PlantScaling]:
    """Scaled generalized plant P: inputs [d1, d2, d3, u], outputs [e1, e2, e3, y1, y2].

    Scaling: u_scaled = u / u_per_unit with u_per_unit = 100 N*m of rocker torque; y1 in mm.
    """
    p = p or Parameters()
    g = linear_model.model(scheme, p)
    torque_per_u = effort_unit_factor(scheme, p)
    sc = PlantScaling(u_per_unit=100.0 / torque_per_u)
    W = weights.tf(scheme)
    plant = control.ss(
        g.A,
        g.B @ np.diag([weights.road_velocity_m_s, sc.u_per_unit]),
        g.C,
        g.D @ np.diag([weights.road_velocity_m_s, sc.u_per_unit]),
        inputs=["d1", "u"],
        outputs=["v_s", "dl_s", "dl_t", "acc"],
    )
    # e3 = W_eff(T_RC): effort weight on the rocker torque of one scaled unit = 100 N*m
    blocks = [
        plant,
        _ss(W["W_Acc"], "acc", "e1"),
        _ss(W["W_TD"], "dl_t", "e2"),
        _ss(W["W_eff"] * 100.0, "u", "e3"),
        _ss(W["W_d2"] / sc.y1_per_unit_m, "d2", "n1"),
        _ss(W["W_d3"] / sc.y2_per_unit_m_s2, "d3", "n2"),
        control.ss(
            [], [], [], [[1.0 / sc.y1_per_unit_m, 1.0]], inputs=["dl_s", "n1"], outputs=["y1"]
        ),
        control.ss(
            [], [], [], [[1.0 / sc.y2_per_unit_m_s2, 1.0]], inputs=["acc", "n2"], outputs=["y2"]
        ),
    ]
    P = control.interconnect(
        blocks,
        inplist=["d1", "d2", "d3", "u"],
        outlist=["e1", "e2", "e3", "y1", "y2"],
        check_unused=False,
    )
    P = control.ss(
        P.A, P.B, P.C, P.D, inputs=["d1", "d2", "d3", "u"], outputs=["e1", "e2", "e3", "y1", "y2"]
    )
    return P, sc


# --------------------------------------------------------------------------------------------
# closed loop and norms (the independent verification)
# --------------------------------------------------------------------------------------------
def _partition(P: control.StateSpace, nu: int, ny: int):
    A, B, C, D = (np.asarray(m, dtype=float) for m in (P.A, P.B, P.C, P.D))
    nw, nz = B.shape[1] - nu, C.shape[0] - ny
    return (
        A,
        B[:, :nw],
        B[:, nw:],
        C[:nz],
        C[nz:],
        D[:nz, :nw],
        D[:nz, nw:],
        D[nz:, :nw],
        D[nz:, nw:],
    )


def lft(P: control.StateSpace, K: control.StateSpace, nu: int, ny: int) -> control.StateSpace:
    """Lower LFT F_l(P, K) with positive feedback u = K y (w -> z), built from the matrices."""
    A, B1, B2, C1, C2, D11, D12, D21, D22 = _partition(P, nu, ny)
    Ak, Bk, Ck, Dk = (np.atleast_2d(np.asarray(m, dtype=float)) for m in (K.A, K.B, K.C, K.D))
    nk = Ak.shape[0] if K.nstates else 0
    if nk == 0:
        Ak, Bk, Ck = np.zeros((0, 0)), np.zeros((0, ny)), np.zeros((nu, 0))
    N = np.linalg.inv(np.eye(nu) - Dk @ D22)  # u = N (Ck xk + Dk C2 x + Dk D21 w)
    ux, uk, uw = N @ Dk @ C2, N @ Ck, N @ Dk @ D21
    yx, yk, yw = C2 + D22 @ ux, D22 @ uk, D21 + D22 @ uw
    Acl = np.block([[A + B2 @ ux, B2 @ uk], [Bk @ yx, Ak + Bk @ yk]])
    Bcl = np.vstack([B1 + B2 @ uw, Bk @ yw])
    Ccl = np.hstack([C1 + D12 @ ux, D12 @ uk])
    Dcl = D11 + D12 @ uw
    return control.ss(Acl, Bcl, Ccl, Dcl)


def hinf_norm(
    sys: control.StateSpace, f_min_hz: float = 1e-3, f_max_hz: float = 1e4, n: int = 1500
) -> tuple[float, float]:
    """(peak largest singular value, frequency [Hz]) on a log sweep, refined around the peak."""

    def peak(freqs):
        H = sys(1j * TWO_PI * freqs)
        H = np.asarray(H).reshape(sys.noutputs, sys.ninputs, -1)
        sv = np.linalg.svd(np.moveaxis(H, -1, 0), compute_uv=False)[:, 0]
        i = int(np.argmax(sv))
        return sv, i

    f = np.logspace(math.log10(f_min_hz), math.log10(f_max_hz), n)
    sv, i = peak(f)
    lo, hi = f[max(i - 1, 0)], f[min(i + 1, n - 1)]
    f2 = np.linspace(lo, hi, 200)
    sv2, j = peak(f2)
    if sv2[j] >= sv[i]:
        return float(sv2[j]), float(f2[j])
    return float(sv[i]), float(f[i])


def is_stable(sys: control.StateSpace, margin: float = 0.0) -> bool:
    return sys.nstates == 0 or bool(np.max(np.linalg.eigvals(sys.A).real) < -margin)


# --------------------------------------------------------------------------------------------
# two-Riccati gamma iteration (Doyle, Glover, Khargonekar, Francis 1989; Zhou-Doyle-Glover ch. 16)
# --------------------------------------------------------------------------------------------
class RiccatiFailure(Exception):
    """No stabilizing, positive semidefinite solution at this gamma (gamma is too small)."""


def _hamiltonian_are(A: np.ndarray, R: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Stabilizing X of A'X + XA + X R X + Q = 0 (R, Q symmetric, R indefinite allowed).

    Stable invariant subspace of H = [[A, R], [-Q, -A']] by an ordered real Schur form; raises
    RiccatiFailure if H has eigenvalues on the imaginary axis or X1 is singular.
    """
    n = A.shape[0]
    H = np.block([[A, R], [-Q, -A.T]])
    ev = np.linalg.eigvals(H)
    scale = max(1.0, float(np.max(np.abs(ev))))
    if np.min(np.abs(ev.real)) < 1e-9 * scale:
        raise RiccatiFailure("Hamiltonian has imaginary-axis eigenvalues")
    T, Z, sdim = scipy.linalg.schur(H, output="real", sort="lhp")
    if sdim != n:
        raise RiccatiFailure(f"stable subspace has dimension {sdim}, expected {n}")
    X1, X2 = Z[:n, :n], Z[n:, :n]
    if np.linalg.cond(X1) > 1e12:
        raise RiccatiFailure("X1 singular (no stabilizing solution)")
    X = np.linalg.solve(X1.T, X2.T).T
    X = 0.5 * (X + X.T)
    resid = A.T @ X + X @ A + X @ R @ X + Q
    if np.linalg.norm(resid) > 1e-6 * max(1.0, np.linalg.norm(X), np.linalg.norm(Q)) * scale:
        raise RiccatiFailure("inaccurate Riccati solution")
    return X


def _inv_sqrt(M: np.ndarray) -> np.ndarray:
    w, V = np.linalg.eigh(0.5 * (M + M.T))
    if np.min(w) <= 1e-14 * max(1.0, np.max(w)):
        raise ValueError("singular D12'D12 or D21 D21' (the problem is not regular, assumption A2)")
    return V @ np.diag(w**-0.5) @ V.T


def central_controller(P: control.StateSpace, nu: int, ny: int, gamma: float) -> control.StateSpace:
    """Central H-inf controller (u = K y) achieving ||F_l(P,K)||_inf < gamma, or RiccatiFailure.

    Requires D11 = 0; D22 != 0 is handled by the loop shift K = K0 (I + D22 K0)^-1. D12, D21 are
    normalized (u = R1^-1/2 u_n, y_n = R2^-1/2 y); cross terms D12'C1, B1 D21' are kept (general
    formulas, Zhou-Doyle-Glover Sec. 16.? / Glover-Doyle 1988). Existence checks: X >= 0, Y >= 0
    stabilizing, rho(XY) < gamma^2.
    """
    A, B1, B2, C1, C2, D11, D12, D21, D22 = _partition(P, nu, ny)
    if np.max(np.abs(D11)) > 1e-12:
        raise ValueError("central_controller needs D11 = 0")
    Su, Sy = _inv_sqrt(D12.T @ D12), _inv_sqrt(D21 @ D21.T)
    B2n, D12n = B2 @ Su, D12 @ Su
    C2n, D21n = Sy @ C2, Sy @ D21
    g2 = 1.0 / gamma**2
    nz, nw = C1.shape[0], B1.shape[1]
    Ax = A - B2n @ D12n.T @ C1
    X = _hamiltonian_are(Ax, g2 * B1 @ B1.T - B2n @ B2n.T, C1.T @ (np.eye(nz) - D12n @ D12n.T) @ C1)
    Ay = A - B1 @ D21n.T @ C2n
    Y = _hamiltonian_are(
        Ay.T, g2 * C1.T @ C1 - C2n.T @ C2n, B1 @ (np.eye(nw) - D21n.T @ D21n) @ B1.T
    )
    tol = 1e-9 * max(1.0, np.linalg.norm(X), np.linalg.norm(Y))
    if np.min(np.linalg.eigvalsh(X)) < -tol or np.min(np.linalg.eigvalsh(Y)) < -tol:
        raise RiccatiFailure("X or Y not positive semidefinite")
    rho = float(np.max(np.abs(np.linalg.eigvals(X @ Y))))
    if rho >= gamma**2 * (1 - 1e-9):
        raise RiccatiFailure(f"rho(XY) = {rho:.4g} >= gamma^2 = {gamma**2:.4g}")
    F = -(B2n.T @ X + D12n.T @ C1)
    L = -(Y @ C2n.T + B1 @ D21n.T)
    Z = np.linalg.inv(np.eye(A.shape[0]) - g2 * Y @ X)
    Ak = A + g2 * B1 @ B1.T @ X + B2n @ F + Z @ L @ (C2n + g2 * D21n @ B1.T @ X)
    Bk, Ck = -Z @ L @ Sy, Su @ F  # back to the un-normalized u, y
    Ak = Ak - Bk @ D22 @ Ck  # loop shift for D22 (central controller has Dk = 0)
    return control.ss(Ak, Bk, Ck, np.zeros((nu, ny)))


def riccati_gamma_iteration(
    P: control.StateSpace,
    nu: int,
    ny: int,
    gamma_hi: float = 10.0,
    rel_tol: float = 1e-3,
    max_iter: int = 200,
) -> tuple[control.StateSpace, float]:
    """Bisection on gamma with :func:`central_controller`; returns (K, gamma) at the smallest
    feasible gamma found (within ``rel_tol``), the controller verified stable in closed loop."""

    def feasible(g):
        try:
            K = central_controller(P, nu, ny, g)
        except RiccatiFailure:
            return None
        return K if is_stable(lft(P, K, nu, ny)) else None

    hi, K_hi = gamma_hi, feasible(gamma_hi)
    it = 0
    while K_hi is None:
        hi *= 4.0
        it += 1
        if it > 30:
            raise RiccatiFailure(
                "no feasible gamma below 1e18: check stabilizability/detectability"
            )
        K_hi = feasible(hi)
    lo = 0.0
    for _ in range(max_iter):
        if hi - lo <= rel_tol * hi:
            break
        mid = 0.5 * (lo + hi) if lo > 0 else hi / 2.0
        K = feasible(mid)
        if K is None:
            lo = mid
        else:
            hi, K_hi = mid, K
    # the central controller at the exact optimum is ill-conditioned: back off by rel_tol
    g = hi * (1 + 2 * rel_tol)
    K = feasible(g) or K_hi
    return K, (g if K is not K_hi else hi)


# --------------------------------------------------------------------------------------------
# SLICOT SB10AD with a sensible initial gamma, in a subprocess with a timeout
# --------------------------------------------------------------------------------------------
def _sb10ad_main() -> None:  # pragma: no cover - runs in the child process
    """Child: read pickled (n, m, np, ncon, nmeas, gamma, A, B, C, D) on stdin, write the result."""
    import sys

    from slycot import sb10ad

    args = pickle.load(sys.stdin.buffer)
    try:
        out = sb10ad(*args, job=1)
        result = ("ok", [out[0], *(np.asarray(o) for o in out[1:5]), np.asarray(out[9])])
    except Exception as exc:  # noqa: BLE001 - reported to the parent as text
        result = ("error", f"{type(exc).__name__}: {exc}")
    pickle.dump(result, sys.stdout.buffer)


def slycot_hinfsyn(
    P: control.StateSpace, nu: int, ny: int, gamma0: float, timeout_s: float = 20.0
) -> tuple[control.StateSpace, float, np.ndarray]:
    """SB10AD (what ``control.hinfsyn`` calls, but from ``gamma0`` instead of 1e100, bisection
    only) in a child process killed after ``timeout_s``. Returns (K, gamma_reported, rcond)."""
    A, B, C, D = (np.asarray(x, dtype=float) for x in (P.A, P.B, P.C, P.D))
    args = (A.shape[0], B.shape[1], C.shape[0], nu, ny, float(gamma0), A, B, C, D)
    root = str(Path(__file__).resolve().parent.parent)
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")])),
    }
    try:
        proc = subprocess.run(
            [sys.executable, "-c", "from drake_systems.hinf import _sb10ad_main; _sb10ad_main()"],
            input=pickle.dumps(args),
            capture_output=True,
            timeout=timeout_s,
            env=env,
            check=False,
        )
    except subprocess.TimeoutExpired:
        raise TimeoutError(f"SB10AD did not finish in {timeout_s:g} s") from None
    try:
        status, payload = pickle.loads(proc.stdout)
    except Exception:  # noqa: BLE001
        raise RuntimeError(
            f"SB10AD child failed: {proc.stderr.decode(errors='replace')[-500:]}"
        ) from None
    if status != "ok":
        raise RuntimeError(f"SB10AD failed: {payload}")
    gam, Ak, Bk, Ck, Dk, rcond = payload
    return control.ss(Ak, Bk, Ck, Dk), float(gam), np.asarray(rcond, dtype=float)


# --------------------------------------------------------------------------------------------
# the design: synthesis + verification + cache
# --------------------------------------------------------------------------------------------
@dataclass
class HinfDesign:
    """A verified H-inf controller in physical units.

    ``controller``: continuous StateSpace, inputs [y1 = dl_s (m), y2 = zddot_s (m/s^2)], output
    u = T_RC* (N*m, torque scheme) or dl_TOR* (m, position scheme), u = K y.
    """

    scheme: str
    method: str
    controller: control.StateSpace
    gamma_reported: float  #: what the synthesis routine claimed
    gamma_verified: float  #: H-inf norm of our own closed loop F_l(P, K), frequency sweep
    peak_hz: float  #: frequency of that peak
    closed_loop_stable: bool
    rcond: list[float] = field(default_factory=list)  #: SB10AD's condition estimates (slycot only)
    weights: Weights = DEFAULT_WEIGHTS
    notes: list[str] = field(default_factory=list)

    @property
    def consistent(self) -> bool:
        """Closed loop stable and its norm within 2 % above the reported gamma."""
        return self.closed_loop_stable and self.gamma_verified <= 1.02 * self.gamma_reported

    def discrete(self, rate_hz: float = 200.0) -> "DiscreteController":
        return DiscreteController.from_continuous(self.controller, 1.0 / rate_hz)


def _unscale(K: control.StateSpace, sc: PlantScaling) -> control.StateSpace:
    # scaled: u_s = K_s [y1_mm, y2];
    # physical: u = u_per_unit * K_s * diag(1/y1_per_unit, 1/y2_per_unit) y
    out = sc.u_per_unit
    inp = np.diag([1.0 / sc.y1_per_unit_m, 1.0 / sc.y2_per_unit_m_s2])
    return control.ss(
        K.A,
        K.B @ inp,
        out * K.C,
        out * K.D @ inp,
        inputs=["suspension_deflection_m", "sprung_acceleration_m_s2"],
        outputs=["rocker_torque_ref_Nm" if sc.u_per_unit == 100.0 else "dl_tor_ref_m"],
    )


def _rescale_to_plant(K_phys: control.StateSpace, sc: PlantScaling) -> control.StateSpace:
    inp = np.diag([sc.y1_per_unit_m, sc.y2_per_unit_m_s2])
    return control.ss(
        K_phys.A, K_phys.B @ inp, K_phys.C / sc.u_per_unit, K_phys.D @ inp / sc.u_per_unit
    )


def verify(P: control.StateSpace, K_scaled: control.StateSpace) -> tuple[bool, float, float]:
    """(closed loop stable, ||F_l(P,K)||_inf, peak frequency Hz) by our own interconnection."""
    cl = lft(P, K_scaled, 1, 2)
    stable = is_stable(cl)
    norm, f = hinf_norm(cl) if stable else (math.inf, float("nan"))
    return stable, norm, f


def synthesize(
    scheme: str,
    p: Parameters | None = None,
    weights: Weights = DEFAULT_WEIGHTS,
    method: str = "riccati",
    timeout_s: float = 20.0,
) -> HinfDesign:
    """Synthesize and verify (no cache). ``method``: "riccati" (ours, default) or "slycot"."""
    p = p or Parameters()
    P, sc = generalized_plant(scheme, p, weights)
    notes: list[str] = []
    if method == "riccati":
        Ks, g = riccati_gamma_iteration(P, 1, 2)
        rcond: list[float] = []
    elif method == "slycot":
        # sensible initial gamma: 4x the open-loop norm bounds the bisection to a few dozen steps
        stable0, n0, _ = verify(P, control.ss([], [], [], np.zeros((1, 2))))
        Ks, g, rc = slycot_hinfsyn(P, 1, 2, gamma0=4.0 * n0, timeout_s=timeout_s)
        rcond = [float(r) for r in rc]
        if min(rcond) < 1e-12:
            notes.append(f"SB10AD rcond {min(rcond):.1e}: ill-conditioned Riccati solution")
    else:
        raise ValueError(f"unknown synthesis method {method!r} (riccati|slycot)")
    stable, norm, f = verify(P, Ks)
    d = HinfDesign(
        scheme=scheme,
        method=method,
        controller=_unscale(Ks, sc),
        gamma_reported=g,
        gamma_verified=norm,
        peak_hz=f,
        closed_loop_stable=stable,
        rcond=rcond,
        weights=weights,
        notes=notes,
    )
    if not d.consistent:
        d.notes.append(
            f"reported gamma {g:.4g} but verified closed-loop norm {norm:.4g} (stable={stable})"
        )
        log.warning("%s H-inf (%s): %s", scheme, method, d.notes[-1])
    return d


def cache_key(scheme: str, p: Parameters, weights: Weights, method: str) -> str:
    """sha256 of everything the synthesis depends on (only the parameters the plant uses)."""
    used = {k: v for k, v in p.as_dict().items() if k in _PLANT_PARAMETERS}
    blob = json.dumps(
        {
            "v": CACHE_VERSION,
            "scheme": scheme,
            "method": method,
            "weights": asdict(weights),
            "params": used,
        },
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:24]


#: Parameters the linear model reads (geometry, masses, stiffnesses): others do not change K.
_PLANT_PARAMETERS = frozenset(
    {
        "sprung_mass_kg",
        "unsprung_mass_kg",
        "strut_stiffness_N_per_m",
        "strut_damping_Ns_per_m",
        "tyre_stiffness_N_per_m",
        "tyre_damping_Ns_per_m",
        "rocker_length_m",
        "pushrod_length_m",
        "gravity_m_s2",
        "wishbone_length_m",
        "wishbone_angle_eq_rad",
        "strut_mount_radius_m",
        "strut_top_y_m",
        "strut_top_z_m",
        "rocker_pivot_y_m",
        "rocker_pivot_z_m",
        "lss_stiffness_Nm_per_rad",
    }
)


def design(
    scheme: str,
    p: Parameters | None = None,
    weights: Weights = DEFAULT_WEIGHTS,
    method: str = "riccati",
    use_cache: bool = True,
) -> HinfDesign:
    """:func:`synthesize` through the on-disk cache ($PALS_CACHE_DIR or ~/.cache/pals)."""
    p = p or Parameters()
    path = cache_dir() / f"hinf-{scheme}-{cache_key(scheme, p, weights, method)}.pkl"
    if use_cache and path.is_file():
        try:
            with path.open("rb") as fh:
                blob = pickle.load(fh)
            K = control.ss(*blob["K"], inputs=blob["inputs"], outputs=blob["outputs"])
            return HinfDesign(controller=K, weights=weights, **blob["meta"])
        except Exception as exc:  # noqa: BLE001 - a corrupt cache entry is recomputed
            log.warning("ignoring unreadable H-inf cache %s: %s", path, exc)
    d = synthesize(scheme, p, weights, method)
    if use_cache:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            K = d.controller
            blob = {
                "K": [np.asarray(K.A), np.asarray(K.B), np.asarray(K.C), np.asarray(K.D)],
                "inputs": list(K.input_labels),
                "outputs": list(K.output_labels),
                "meta": {
                    "scheme": d.scheme,
                    "method": d.method,
                    "gamma_reported": d.gamma_reported,
                    "gamma_verified": d.gamma_verified,
                    "peak_hz": d.peak_hz,
                    "closed_loop_stable": d.closed_loop_stable,
                    "rcond": d.rcond,
                    "notes": d.notes,
                },
            }
            tmp = path.with_suffix(f".tmp{os.getpid()}")
            with tmp.open("wb") as fh:
                pickle.dump(blob, fh)
            os.replace(tmp, path)
        except OSError as exc:
            log.warning("cannot write H-inf cache %s: %s", path, exc)
    return d


def band_gains(K: control.StateSpace, freqs_hz=BAND_FREQUENCIES_HZ) -> dict[str, list[float]]:
    """|K(j 2 pi f)| from each measurement, in physical units per unit input."""
    H = np.asarray(K(1j * TWO_PI * np.asarray(freqs_hz, dtype=float))).reshape(1, 2, -1)
    return {
        "frequency_hz": [float(f) for f in freqs_hz],
        "from_suspension_deflection": [float(v) for v in np.abs(H[0, 0])],
        "from_sprung_acceleration": [float(v) for v in np.abs(H[0, 1])],
    }


# --------------------------------------------------------------------------------------------
# discrete controller (plain numpy: the CAN controller node runs this)
# --------------------------------------------------------------------------------------------
class DiscreteController:
    """x[k+1] = A x[k] + B y[k],  u[k] = C x[k] + D y[k];  ``dt`` in s.

    Discretized with Tustin (bilinear): it maps the stable continuous controller to a stable
    discrete one and keeps its frequency response within 0.4 % over 0.1-5 Hz at 200 Hz (measured
    with the default weights; 8 % at 20 Hz, where the warping tan(w dt/2)/(dt/2) moves the
    controller's features). The command latency of one SYNC
    period (CiA 301: u computed at SYNC k acts at SYNC k+1) is applied by the caller, not here.
    """

    def __init__(self, A, B, C, D, dt: float):
        self.A, self.B, self.C, self.D = (
            np.atleast_2d(np.asarray(m, dtype=float)) for m in (A, B, C, D)
        )
        self.dt = float(dt)
        self.x = np.zeros(self.A.shape[0])

    @classmethod
    def from_continuous(cls, K: control.StateSpace, dt: float) -> "DiscreteController":
        Kd = control.c2d(control.ss(K.A, K.B, K.C, K.D), dt, method="tustin")
        return cls(Kd.A, Kd.B, Kd.C, Kd.D, dt)

    @property
    def nstates(self) -> int:
        return self.A.shape[0]

    def reset(self) -> None:
        self.x = np.zeros(self.nstates)

    def output(self, y) -> np.ndarray:
        return self.C @ self.x + self.D @ np.asarray(y, dtype=float)

    def step(self, y) -> np.ndarray:
        """u[k] from y[k], then advance the state to k+1. y = [dl_s (m), zddot_s (m/s^2)]."""
        y = np.asarray(y, dtype=float)
        u = self.C @ self.x + self.D @ y
        self.x = self.A @ self.x + self.B @ y
        return u

    def as_statespace(self) -> control.StateSpace:
        return control.ss(self.A, self.B, self.C, self.D, self.dt)
