"""Symbolic derivation of the UMM equations of motion (eqs 1-10) and the code generator.

Exact in all angles: kinematics (eqs 1-5) -> kinetic and potential energy (eqs 6-7) -> Lagrange (eq 9)
-> M(q) ddq + C(q, dq) + G(q) (eq 10, without the stiffness, damping and friction vectors, which are
linear and live in `model.py`). `python -m umm_engine.model.derive` rewrites `_generated.py`; a test proves
that file equals what this module generates and evaluates to the same numbers as the sympy expressions.

The simulator's hot path, `dynamics` (M and h = C + G together), is generated from a second, equivalent
formulation (`derive_structured`, projected Newton-Euler / Kane): small per-body kinematic pieces assembled
without expanding: 441 operations after common-subexpression elimination where the expanded
Lagrangian needs 3136. Tests hold the two formulations together.
"""

from __future__ import annotations

import functools
from pathlib import Path

import sympy as sp
from sympy.printing.pycode import PythonCodePrinter

Q_NAMES = ("p_mz", "alpha_m", "beta_m", "theta_p1", "theta_p2", "p_s")
PARAM_NAMES = (
    "m_m",
    "I_m_x",
    "I_m_y",
    "I_m_z",
    "m_p_1",
    "m_p_2",
    "I_p_1",
    "I_p_2",
    "r_p01_x",
    "r_p01_y",
    "r_p01_z",
    "r_p02_x",
    "r_p02_y",
    "r_p02_z",
    "r_pc0_x",
    "r_pc0_y",
    "r_pc0_z",
    "m_s",
    "I_s_x",
    "I_s_y",
    "I_s_z",
    "r_s0_x",
    "r_s0_y",
    "r_s0_z",
    "g",
    "p_mx",
    "p_my",
)


def _rx(a: sp.Expr) -> sp.Matrix:
    return sp.Matrix([[1, 0, 0], [0, sp.cos(a), -sp.sin(a)], [0, sp.sin(a), sp.cos(a)]])


def _ry(b: sp.Expr) -> sp.Matrix:
    return sp.Matrix([[sp.cos(b), 0, sp.sin(b)], [0, 1, 0], [-sp.sin(b), 0, sp.cos(b)]])


@functools.cache
def derive() -> dict[str, object]:
    """Energies, M, C, G, end effector and the Jacobian pieces, as sympy objects."""
    q = sp.Matrix(sp.symbols("q0:6"))
    dq = sp.Matrix(sp.symbols("dq0:6"))
    a = sp.Matrix(sp.symbols("a0:6"))  # a free vector for d(M a)/dq
    P = {n: sp.Symbol(n) for n in PARAM_NAMES}
    p_mz, alpha, beta, th1, th2, p_s = q
    g = P["g"]

    # Eq 1 with gamma = 0; eq 2 body angular velocity [dalpha cos b, dbeta, dalpha sin b].
    R = _rx(alpha) * _ry(beta)
    w_m = sp.Matrix([dq[1] * sp.cos(beta), dq[2], dq[1] * sp.sin(beta)])
    p_m = sp.Matrix([P["p_mx"], P["p_my"], p_mz])

    def vec(prefix: str) -> sp.Matrix:
        return sp.Matrix([P[f"{prefix}_x"], P[f"{prefix}_y"], P[f"{prefix}_z"]])

    # Eq 3: pendulum COMs and slider COM (= end effector, eq 3c).
    pend = []
    for k, th in ((1, th1), (2, th2)):
        joint = p_m + R * vec(f"r_p0{k}")
        pend.append(joint + R * _rx(th) * vec("r_pc0"))
    p_e = p_m + R * (vec("r_s0") + sp.Matrix([0, 0, p_s]))

    def velocity(pos: sp.Matrix) -> sp.Matrix:
        return pos.jacobian(q) * dq

    I_m = sp.diag(P["I_m_x"], P["I_m_y"], P["I_m_z"])
    I_s = sp.diag(P["I_s_x"], P["I_s_y"], P["I_s_z"])
    half = sp.Rational(1, 2)
    # Eq 6. Pendulum k spins about its own X axis at w_m,x + dtheta_k (eq 5; I_p about X only).
    ke = half * P["m_m"] * dq[0] ** 2 + half * (w_m.T * I_m * w_m)[0]
    for k, (pos, dth) in enumerate(zip(pend, (dq[3], dq[4]), strict=True), start=1):
        v = velocity(pos)
        ke += half * P[f"m_p_{k}"] * (v.T * v)[0] + half * P[f"I_p_{k}"] * (w_m[0] + dth) ** 2
    v_s = velocity(p_e)
    ke += half * P["m_s"] * (v_s.T * v_s)[0] + half * (w_m.T * I_s * w_m)[0]
    # Eq 7, gravity along -Y.
    pe = g * (P["m_m"] * P["p_my"] + P["m_p_1"] * pend[0][1] + P["m_p_2"] * pend[1][1] + P["m_s"] * p_e[1])

    M = sp.hessian(ke, dq)
    M = sp.Matrix(6, 6, lambda i, j: sp.expand(M[i, j]) if i <= j else 0)
    M = sp.Matrix(6, 6, lambda i, j: M[min(i, j), max(i, j)])
    Mdq = M * dq
    # Eq 9: d/dt(dL/ddq) - dL/dq = M ddq + (dM/dt) dq - 1/2 d(dq' M dq)/dq + G.
    C = Mdq.jacobian(q) * dq - half * (dq.T * M * dq).jacobian(q).T
    G = sp.Matrix([pe]).jacobian(q).T
    return {
        "q": q,
        "dq": dq,
        "a": a,
        "P": P,
        "kinetic": ke,
        "potential": pe,
        "M": M,
        "C": C,
        "G": G,
        "p_e": p_e,
        "dMa_dq": (M * a).jacobian(q),
        "dC_dq": C.jacobian(q),
        "dC_ddq": C.jacobian(dq),
        "dG_dq": G.jacobian(q),
    }


def _cross(a: sp.Matrix, b: sp.Matrix) -> sp.Matrix:
    return sp.Matrix([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _dot(a: sp.Matrix, b: sp.Matrix) -> sp.Expr:
    return sum((x * y for x, y in zip(a, b, strict=True)), sp.S.Zero)


@functools.cache
def derive_structured() -> dict[str, object]:
    """M(q) and h(q, dq) = C + G of eq 10 in projected Newton-Euler (Kane) form, kept unexpanded.

    The same model as `derive()` (the same kinematics, eqs 1-5, and energies, eqs 6-7), arranged so
    that only small per-body expressions appear. Velocities of the point masses (pendulum COMs,
    slider COM) are written in the platform frame B: a point at r(q) in B (r depends on its own
    joint only) moves with v_B = J_B dq, J_B[:, i] = R' dp_m/dq_i + W[:, i] x r + dr/dq_i, where
    w_m = W dq (eq 2) is the platform's body angular velocity, and its acceleration at ddq = 0 is
    a_B = dw_vp x r + w x (w x r) + 2 w x dr + ddr_vp (p_m is linear in q). Then for T = m |v|^2 / 2
    Lagrange gives M += m J_B' J_B and C += m J_B' a_B, and gravity G += m g J_B' (R' e_y).
    Rotational energies T = w' I w / 2 with w = W dq (platform and slider: w_m, I_m + I_s; pendulum k:
    the scalar w_m,x + dtheta_k, I_pk, eq 5) give, by Lagrange on that quadratic form,
    M += W' I W and C += W' I (dW dq) + dW' I w - [w' I (dW/dq_j dq)]_j with dW = sum_j dW/dq_j dq_j.
    """
    q = sp.Matrix(sp.symbols("q0:6"))
    dq = sp.Matrix(sp.symbols("dq0:6"))
    P = {n: sp.Symbol(n) for n in PARAM_NAMES}
    p_mz, alpha, beta, th1, th2, p_s = q
    M = [[sp.S.Zero] * 6 for _ in range(6)]
    h = [sp.S.Zero] * 6

    def vec(prefix: str) -> sp.Matrix:
        return sp.Matrix([P[f"{prefix}_x"], P[f"{prefix}_y"], P[f"{prefix}_z"]])

    def d_dt(expr: sp.Matrix) -> sp.Matrix:
        """Time derivative at ddq = 0 (the velocity-product part)."""
        return expr.jacobian(q) * dq

    R = _rx(alpha) * _ry(beta)
    p_m = sp.Matrix([P["p_mx"], P["p_my"], p_mz])
    W_m = sp.Matrix([[0, sp.cos(beta), 0, 0, 0, 0], [0, 0, 1, 0, 0, 0], [0, sp.sin(beta), 0, 0, 0, 0]])
    w = W_m * dq  # eq 2
    dw = d_dt(w)
    dp_m_B = [R.T * p_m.diff(qi) for qi in q]  # R' dp_m/dq_i: only i = 0 (R' e_z) is nonzero
    gravity_B = R.T * sp.Matrix([0, P["g"], 0])

    def add_point(m: sp.Symbol, r: sp.Matrix, joint: int) -> None:
        dr = r.diff(q[joint])
        J = [dp_m_B[i] + _cross(W_m[:, i], r) + (dr if i == joint else sp.zeros(3, 1)) for i in range(6)]
        a = _cross(dw, r) + _cross(w, _cross(w, r)) + 2 * _cross(w, dr * dq[joint]) + d_dt(dr * dq[joint])
        a += gravity_B
        for i in range(6):
            for j in range(i, 6):
                # J[0] = R' e_z has unit length: the sum of sin^2 + cos^2 that would otherwise be evaluated.
                M[i][j] += m if i == j == 0 else m * _dot(J[i], J[j])
            h[i] += m * _dot(J[i], a)

    def add_rotation(I: sp.Matrix, W: sp.Matrix) -> None:
        ww = W * dq
        dW = [W.diff(qj) for qj in q]
        W_dot = sum((dW[j] * dq[j] for j in range(6)), sp.zeros(*W.shape))
        IW = I * W
        Iw = I * ww
        IdWdq = I * (W_dot * dq)
        for i in range(6):
            for j in range(i, 6):
                M[i][j] += _dot(W[:, i], IW[:, j])
            h[i] += _dot(W[:, i], IdWdq) + _dot(W_dot[:, i], Iw) - _dot(Iw, dW[i] * dq)

    M[0][0] += P["m_m"]  # the platform's COM p_m moves along Z only
    add_rotation(sp.diag(*(P[f"I_m_{c}"] + P[f"I_s_{c}"] for c in "xyz")), W_m)  # slider turns with w_m
    for k, (th, joint) in enumerate(((th1, 3), (th2, 4)), start=1):
        add_point(P[f"m_p_{k}"], vec(f"r_p0{k}") + _rx(th) * vec("r_pc0"), joint)  # eq 3b in B
        W_p = W_m[0, :] + sp.Matrix([[1 if i == joint else 0 for i in range(6)]])
        add_rotation(sp.Matrix([[P[f"I_p_{k}"]]]), W_p)  # eq 5: I_pk about the pendulum's X axis only
    add_point(P["m_s"], vec("r_s0") + sp.Matrix([0, 0, p_s]), 5)  # eq 3c in B
    upper = [M[i][j] for i in range(6) for j in range(i, 6)]
    return {"q": q, "dq": dq, "P": P, "M_upper": upper, "h": h}


# name, arguments, outputs (key in derive(), shape), docstring
_FUNCTIONS = (
    ("mass_matrix", ("q", "p"), ("M", (6, 6)), "Inertia matrix M(q) of eq 10 (symmetric)."),
    ("coriolis", ("q", "dq", "p"), ("C", (6,)), "Coriolis and centripetal vector C(q, dq) of eq 10."),
    ("gravity", ("q", "p"), ("G", (6,)), "Gravity vector G(q) = dV/dq of eq 10."),
    ("end_effector", ("q", "p"), ("p_e", (3,)), "End-effector (slider COM) position p_e, eq 3c."),
    ("d_mass_a", ("q", "a", "p"), ("dMa_dq", (6, 6)), "Jacobian d(M(q) a)/dq for a fixed vector a."),
    ("d_coriolis_dq", ("q", "dq", "p"), ("dC_dq", (6, 6)), "Jacobian dC/dq."),
    ("d_coriolis_ddq", ("q", "dq", "p"), ("dC_ddq", (6, 6)), "Jacobian dC/d(dq)."),
    ("d_gravity_dq", ("q", "p"), ("dG_dq", (6, 6)), "Jacobian dG/dq."),
)
_SCALARS = (
    ("kinetic_energy", ("q", "dq", "p"), "kinetic", "Kinetic energy, eq 6, J."),
    ("potential_energy", ("q", "p"), "potential", "Gravitational potential energy, eq 7, J."),
)


def _substitutions(d: dict[str, object], args: tuple[str, ...]) -> dict[sp.Symbol, sp.Symbol]:
    subs: dict[sp.Symbol, sp.Symbol] = {}
    for arg in args:
        if arg == "p":
            for i, name in enumerate(PARAM_NAMES):
                subs[d["P"][name]] = sp.Symbol(f"p[{i}]")
        else:
            for i, s in enumerate(d[arg]):
                subs[s] = sp.Symbol(f"{arg}[{i}]")
    return subs


def _emit_dynamics() -> str:
    """M(q) and h(q, dq) = C + G in one function, sharing subexpressions (the simulator's hot path).

    Generated from the structured (Kane) form of `derive_structured`; zeros of M are exact zeros. Two
    functions from one common-subexpression elimination: `dynamics(q, dq, p, M, h)` and
    `dynamics_state(x, p, M)`, the same code reading q_i = x[2i], dq_i = x[2i+1] from the state and
    returning h as a tuple, so that a compiled caller needs no array views (each costs a reference count).
    """
    d = derive_structured()
    subs = _substitutions(d, ("q", "dq", "p"))
    exprs = [sp.sympify(e).xreplace(subs) for e in d["M_upper"] + d["h"]]
    replacements, reduced = sp.cse(exprs, symbols=sp.numbered_symbols("t"), optimizations="basic")
    printer = PythonCodePrinter({"fully_qualified_modules": False})
    to_state = {subs[d["q"][i]]: sp.Symbol(f"x[{2 * i}]") for i in range(6)}
    to_state |= {subs[d["dq"][i]]: sp.Symbol(f"x[{2 * i + 1}]") for i in range(6)}
    pairs = [(i, j) for i in range(6) for j in range(i, 6)]
    out = []
    for state in (False, True):

        def show(expr: sp.Expr, state: bool = state) -> str:
            return printer.doprint(expr.xreplace(to_state) if state else expr)

        if state:
            lines = [
                "def dynamics_state(x, p, M):",
                '    """`dynamics` at the state x (eq 12 order): writes M(q), returns h = C + G as a 6-tuple."""',
            ]
        else:
            lines = [
                "def dynamics(q, dq, p, M, h):",
                '    """M(q) and h = C(q, dq) + G(q) of eq 10 together (projected Newton-Euler form, shared',
                '    subexpressions); equal to mass_matrix, coriolis + gravity up to rounding."""',
            ]
        lines += [f"    {sym} = {show(expr)}" for sym, expr in replacements]
        for (i, j), expr in zip(pairs, reduced[: len(pairs)], strict=True):
            lines.append(f"    M[{i}, {j}] = {show(expr)}")
            if i != j:
                lines.append(f"    M[{j}, {i}] = M[{i}, {j}]")
        for i, expr in enumerate(reduced[len(pairs) :]):
            lines.append(f"    h{i} = {show(expr)}" if state else f"    h[{i}] = {show(expr)}")
        if state:
            lines.append("    return h0, h1, h2, h3, h4, h5")
        out.append("\n".join(lines) + "\n")
    return "\n\n".join(out)


def _emit(
    name: str,
    args: tuple[str, ...],
    exprs: list[sp.Expr],
    out_shape: tuple[int, ...] | None,
    doc: str,
    d: dict[str, object],
) -> str:
    subs = _substitutions(d, args)
    exprs = [sp.sympify(e).xreplace(subs) for e in exprs]
    replacements, reduced = sp.cse(exprs, symbols=sp.numbered_symbols("t"), optimizations="basic")
    printer = PythonCodePrinter({"fully_qualified_modules": False})
    sig = ", ".join(args + (("out",) if out_shape else ()))
    lines = [f"def {name}({sig}):", f'    """{doc}"""']
    for sym, expr in replacements:
        lines.append(f"    {sym} = {printer.doprint(expr)}")
    if out_shape is None:
        lines.append(f"    return {printer.doprint(reduced[0])}")
    else:
        for flat_index, expr in enumerate(reduced):
            index = flat_index if len(out_shape) == 1 else f"{flat_index // out_shape[1]}, {flat_index % out_shape[1]}"
            lines.append(f"    out[{index}] = {printer.doprint(expr)}")
        lines.append("    return out")
    return "\n".join(lines) + "\n"


def generate() -> str:
    """Source text of `_generated.py`."""
    d = derive()
    parts = [
        '"""GENERATED by `python -m umm_engine.model.derive` from the symbolic model in derive.py. Do not edit."""\n',
        "from math import cos, sin  # noqa: F401\n",
        f"PARAM_NAMES = {PARAM_NAMES!r}\n",
        f"Q_NAMES = {Q_NAMES!r}\n",
    ]
    for name, args, key, doc in _SCALARS:
        parts.append(_emit(name, args, [d[key]], None, doc, d))
    for name, args, (key, shape), doc in _FUNCTIONS:
        parts.append(_emit(name, args, list(sp.Matrix(d[key])), shape, doc, d))
    parts.append(_emit_dynamics())
    return "\n\n".join(parts)


def generated_path() -> Path:
    return Path(__file__).with_name("_generated.py")


def main() -> None:
    generated_path().write_text(generate())
    print(f"wrote {generated_path()}")
    # numba's on-disk cache checks only the source file of each cached function, not the files of the
    # functions it calls or inlines (_kernels.py, simulate.py, ... inline or link _generated.py): drop it.
    stale = [f for f in generated_path().parent.glob("__pycache__/*") if f.suffix in (".nbi", ".nbc")]
    for f in stale:
        f.unlink(missing_ok=True)
    print(f"removed {len(stale)} numba cache files")


if __name__ == "__main__":
    main()
