"""Symbolic derivation of the UMM equations of motion (eqs 1-10) and the code generator.

Exact in all angles: kinematics (eqs 1-5) -> kinetic and potential energy (eqs 6-7) -> Lagrange (eq 9)
-> M(q) ddq + C(q, dq) + G(q) (eq 10, without the stiffness, damping and friction vectors, which are
linear and live in `model.py`). `python -m umm_engine.derive` rewrites `_generated.py`; a test proves
that file equals what this module generates and evaluates to the same numbers as the sympy expressions.
"""

from __future__ import annotations

import functools
from pathlib import Path

import sympy as sp
from sympy.printing.pycode import PythonCodePrinter

Q_NAMES = ("p_mz", "alpha_m", "beta_m", "theta_p1", "theta_p2", "p_s")
PARAM_NAMES = (
    "m_m", "I_m_x", "I_m_y", "I_m_z",
    "m_p_1", "m_p_2", "I_p_1", "I_p_2",
    "r_p01_x", "r_p01_y", "r_p01_z", "r_p02_x", "r_p02_y", "r_p02_z",
    "r_pc0_x", "r_pc0_y", "r_pc0_z",
    "m_s", "I_s_x", "I_s_y", "I_s_z", "r_s0_x", "r_s0_y", "r_s0_z",
    "g", "p_mx", "p_my",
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
        "q": q, "dq": dq, "a": a, "P": P,
        "kinetic": ke, "potential": pe, "M": M, "C": C, "G": G, "p_e": p_e,
        "dMa_dq": (M * a).jacobian(q),
        "dC_dq": C.jacobian(q), "dC_ddq": C.jacobian(dq), "dG_dq": G.jacobian(q),
    }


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


def _emit_dynamics(d: dict[str, object]) -> str:
    """M(q) and h(q, dq) = C + G in one function, sharing subexpressions (the simulator's hot path)."""
    subs = _substitutions(d, ("q", "dq", "p"))
    M = sp.Matrix(d["M"])
    upper = [M[i, j] for i in range(6) for j in range(i, 6)]
    h = list(sp.Matrix(d["C"]) + sp.Matrix(d["G"]))
    exprs = [sp.sympify(e).xreplace(subs) for e in upper + h]
    replacements, reduced = sp.cse(exprs, symbols=sp.numbered_symbols("t"), optimizations="basic")
    printer = PythonCodePrinter({"fully_qualified_modules": False})
    lines = ["def dynamics(q, dq, p, M, h):",
             '    """M(q) and h = C(q, dq) + G(q) of eq 10 together (shared subexpressions)."""']
    lines += [f"    {sym} = {printer.doprint(expr)}" for sym, expr in replacements]
    pairs = [(i, j) for i in range(6) for j in range(i, 6)]
    for (i, j), expr in zip(pairs, reduced[: len(pairs)], strict=True):
        lines.append(f"    M[{i}, {j}] = {printer.doprint(expr)}")
        if i != j:
            lines.append(f"    M[{j}, {i}] = M[{i}, {j}]")
    for i, expr in enumerate(reduced[len(pairs):]):
        lines.append(f"    h[{i}] = {printer.doprint(expr)}")
    return "\n".join(lines) + "\n"


def _emit(name: str, args: tuple[str, ...], exprs: list[sp.Expr], out_shape: tuple[int, ...] | None,
          doc: str, d: dict[str, object]) -> str:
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
        '"""GENERATED by `python -m umm_engine.derive` from the symbolic model in derive.py. Do not edit."""\n',
        "from math import cos, sin  # noqa: F401\n",
        f"PARAM_NAMES = {PARAM_NAMES!r}\n",
        f"Q_NAMES = {Q_NAMES!r}\n",
    ]
    for name, args, key, doc in _SCALARS:
        parts.append(_emit(name, args, [d[key]], None, doc, d))
    for name, args, (key, shape), doc in _FUNCTIONS:
        parts.append(_emit(name, args, list(sp.Matrix(d[key])), shape, doc, d))
    parts.append(_emit_dynamics(d))
    return "\n\n".join(parts)


def generated_path() -> Path:
    return Path(__file__).with_name("_generated.py")


def main() -> None:
    generated_path().write_text(generate())
    print(f"wrote {generated_path()}")


if __name__ == "__main__":
    main()
