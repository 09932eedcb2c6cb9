"""Out-of-plane cable stiffness as a function of the in-plane platform position (Sec. 4.3, Appendix B).

Table 1 gives K_z, K_a, K_b, K_za identified at the centre of the frame, (p_mx, p_my) = (0, 0).
Sec. 4.3 moves the platform to (-0.1, +-0.05) m and Appendix B says the out-of-plane stiffness then
changes (eq B.2-B.3: a position-dependent part K_md(p_mx, p_my)). This module gives that dependence
from the cable geometry with a taut-string model (full derivation and every assumption in
docs/STIFFNESS.md):

- four cable sets (12 cables = 4 winches x 3 cables) run in the X-Y plane from the frame corners
  (+-l_fl/2, +-l_fh/2) to the nearest platform corners (+-l_bl/2, +-l_bh/2) (platform frame, about its COM);
- every cable carries the same tension T, held constant with position (the paper keeps "maximum
  allowable cable tensions", Sec. 4.1); T cancels in the normalisation below;
- a taut string of tension T and length L resists an out-of-plane (Z) end displacement dz with
  k = T / L; an attachment at platform-frame (x_i, y_i) moves by dz_i = p_mz + y_i alpha - x_i beta
  (R = Rx(alpha) Ry(beta), eq 1, small angles), so the generalised stiffness on [p_mz, alpha, beta] is
  K_geo = sum_i k_i a_i a_i^T with a_i = [1, y_i, -x_i];
- K_geo is normalised to Table 1 at the centre: K = D K_geo(p) D with D = diag(sqrt(K_table / diag K_geo(0))),
  so every diagonal entry is K_table,jj K_geo,jj(p) / K_geo,jj(0) and (0, 0) gives Table 1 exactly. The
  same congruence scales the off-diagonal couplings (zero at the centre by symmetry), which keeps K
  symmetric positive semi-definite and keeps the geometric correlation K_ij / sqrt(K_ii K_jj);
- K_za (Table 1, identified by response matching, not geometric) is kept at its table value.

The couplings are exposed (`CableStiffness.coupling`) and applied to a plant as the constant stiffness
of its effects (`CableStiffness.effect()`, a `PlantEffects`): K_coupling [p_mz, alpha, beta] on the
left-hand side of rows 1-3 of eq 10, compiled into the kernels and included in the Jacobians.
`workspace_indices` maps the Appendix B indices J and kappa (eq B.4) of K_mest and K_md over the in-plane
workspace (Fig. 14; `umm indices` plots it). `python -m umm_engine.model.stiffness` prints the table quoted in
docs/STIFFNESS.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from umm_engine.model.effects.plant import PlantEffects
from umm_engine.model.params import ParameterError, Params

#: The four cable sets, in the order of `CableStiffness.lengths`: (sign of x, sign of y) of their corner.
CABLE_SETS = ("lower-left", "lower-right", "upper-right", "upper-left")
_CORNER_SIGNS = ((-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0))
#: Cables per set (12 cables, 4 winches); they share exit and attachment (x, y), so it cancels in K.
CABLES_PER_SET = 3
#: The Sec. 4.3 example positions (p_mx, p_my), m, and the centre.
PAPER_POSITIONS = ((0.0, 0.0), (-0.1, 0.05), (-0.1, -0.05))
#: Names of the out-of-plane coordinates the 3x3 matrices act on.
OUT_OF_PLANE = ("p_mz", "alpha_m", "beta_m")


@dataclass(frozen=True, eq=False)
class CableStiffness:
    """Out-of-plane stiffness at one in-plane position (arrays are read-only).

    Units: K_z N/m; K_a, K_b N m/rad; K_za N (it multiplies p_mz in the alpha row, eq 10). `matrix` acts
    on [p_mz, alpha_m, beta_m]: entries [0, 1], [0, 2] in N/rad (= N m/m), [1, 2] in N m/rad.
    """

    p_mx: float  #: in-plane position X, m
    p_my: float  #: in-plane position Y, m
    K_z: float  #: N/m
    K_a: float  #: N m/rad
    K_b: float  #: N m/rad
    K_za: float  #: N, Table 1 value (position-independent, see module docstring)
    matrix: np.ndarray  #: (3, 3) symmetric PSD normalised geometric stiffness; diagonal = (K_z, K_a, K_b)
    lengths: tuple[float, float, float, float]  #: in-plane cable length per set (CABLE_SETS order), m
    geometric: np.ndarray  #: (3, 3) un-normalised sum_i a_i a_i^T / L_i per unit tension (all 12 cables)
    table: tuple[float, float, float]  #: the centre values (K_z, K_a, K_b) the normalisation reproduces

    @property
    def coupling(self) -> np.ndarray:
        """Off-diagonal part of `matrix` (3, 3), zero diagonal: what F_K of eq 10 lacks."""
        c = self.matrix.copy()
        np.fill_diagonal(c, 0.0)
        return c

    @property
    def K_mest(self) -> np.ndarray:
        """The model's stiffness matrix of eq B.1 at this position: [[K_z,0,0],[K_za,K_a,0],[0,0,K_b]]."""
        return np.array([[self.K_z, 0.0, 0.0], [self.K_za, self.K_a, 0.0], [0.0, 0.0, self.K_b]])

    @property
    def K_plant(self) -> np.ndarray:
        """Total out-of-plane stiffness with the couplings applied: K_mest + coupling."""
        return self.K_mest + self.coupling

    @property
    def K_md(self) -> np.ndarray:
        """Position-induced part, K(p) - K(0) (our reading of K_md(p_mx, p_my) in eq B.2-B.3)."""
        return self.matrix - np.diag(self.table)

    def effect(self) -> PlantEffects:
        """Plant effects applying `coupling` as a constant stiffness (rows 1-3 of eq 10): Model(params, s.effect())."""
        return PlantEffects(stiffness=self.coupling)

    def as_dict(self) -> dict[str, object]:
        """JSON-serialisable view (plain floats and lists)."""
        return {
            "p_mx": self.p_mx,
            "p_my": self.p_my,
            "K_z": self.K_z,
            "K_a": self.K_a,
            "K_b": self.K_b,
            "K_za": self.K_za,
            "matrix": self.matrix.tolist(),
            "coupling": self.coupling.tolist(),
            "lengths": dict(zip(CABLE_SETS, self.lengths, strict=True)),
            "cables_per_set": CABLES_PER_SET,
        }


def _check_position(params: Params, p_mx: float, p_my: float) -> None:
    """ValueError (ParameterError) naming the field if the platform would touch or leave the frame."""
    for name, value, frame, body, fname, bname in (
        ("p_mx", p_mx, params.l_fl, params.l_bl, "l_fl", "l_bl"),
        ("p_my", p_my, params.l_fh, params.l_bh, "l_fh", "l_bh"),
    ):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ParameterError(f"{name} = {value!r} m: must be a finite number")
        limit = 0.5 * (frame - body)
        if not abs(value) < limit:
            raise ParameterError(
                f"{name} = {value!r} m: the platform ({bname} = {body} m) would leave the frame "
                f"({fname} = {frame} m); allowed |{name}| < {limit:.4f} m"
            )


def _geometry(params: Params, p_mx: float, p_my: float) -> tuple[np.ndarray, tuple[float, ...]]:
    """(sum_i a_i a_i^T / L_i over all 12 cables for unit tension, per-set lengths in m)."""
    K = np.zeros((3, 3))
    lengths = []
    for sx, sy in _CORNER_SIGNS:
        x_i, y_i = sx * params.l_bl / 2, sy * params.l_bh / 2  # attachment, platform frame
        dx = sx * params.l_fl / 2 - (p_mx + x_i)  # frame corner minus attachment, in-plane
        dy = sy * params.l_fh / 2 - (p_my + y_i)
        L = math.hypot(dx, dy)
        a = np.array([1.0, y_i, -x_i])  # dz_i = p_mz + y_i alpha - x_i beta
        K += CABLES_PER_SET * np.outer(a, a) / L
        lengths.append(L)
    return K, tuple(lengths)


def stiffness_at(params: Params, p_mx: float, p_my: float) -> CableStiffness:
    """Out-of-plane stiffness at in-plane position (p_mx, p_my) in m.

    `params` must carry the centre (Table 1) stiffness; its own p_mx, p_my are ignored. Raises
    ParameterError (a ValueError) if the platform would touch or leave the frame.
    """
    _check_position(params, p_mx, p_my)
    geo0, _ = _geometry(params, 0.0, 0.0)
    geo, lengths = _geometry(params, float(p_mx), float(p_my))
    table = (params.K_z, params.K_a, params.K_b)
    d = np.sqrt(np.array(table) / np.diag(geo0))
    K = d[:, None] * geo * d[None, :]
    K = 0.5 * (K + K.T)
    K[np.diag_indices(3)] = np.array(table) * np.diag(geo) / np.diag(geo0)  # exact ratio form
    K.setflags(write=False)
    geo.setflags(write=False)
    return CableStiffness(
        p_mx=float(p_mx),
        p_my=float(p_my),
        K_z=float(K[0, 0]),
        K_a=float(K[1, 1]),
        K_b=float(K[2, 2]),
        K_za=float(params.K_za),
        matrix=K,
        lengths=lengths,
        geometric=geo,
        table=tuple(float(v) for v in table),
    )


def params_at(params: Params, p_mx: float, p_my: float) -> Params:
    """A copy of `params` (centre stiffness) with K_z, K_a, K_b of position (p_mx, p_my) and p_mx, p_my set.

    The couplings are not part of Params: apply `stiffness_at(...).effect()` to the plant for them.
    """
    s = stiffness_at(params, p_mx, p_my)
    return params.replace(K_z=s.K_z, K_a=s.K_a, K_b=s.K_b, p_mx=float(p_mx), p_my=float(p_my))


def performance_indices(K: np.ndarray) -> tuple[float, float]:
    """Appendix B (eq B.4): J = lambda' lambda and kappa = l_max^2 l_min^2 / (l_max^2 + l_min^2).

    lambda are the eigenvalues of the square matrix K (e.g. K_mest, N/m and N m/rad mixed as in the
    paper); l_max, l_min the largest and smallest of them. Raises ValueError for a non-square matrix or
    complex eigenvalues (the indices are defined for real spectra). kappa = 0 if every eigenvalue is 0.
    """
    K = np.asarray(K, dtype=float)
    if K.ndim != 2 or K.shape[0] != K.shape[1] or K.size == 0:
        raise ValueError(f"K: shape {K.shape}, must be a non-empty square matrix")
    if np.allclose(K, K.T, rtol=0.0, atol=1e-12 * max(1.0, float(np.max(np.abs(K))))):
        lam = np.linalg.eigvalsh(0.5 * (K + K.T))
    else:
        ev = np.linalg.eigvals(K)
        scale = max(1.0, float(np.max(np.abs(ev))))
        if np.max(np.abs(ev.imag)) > 1e-9 * scale:
            raise ValueError(f"K: complex eigenvalues {ev}; the indices need a real spectrum")
        lam = np.sort(ev.real)
    J = float(lam @ lam)
    lmax2, lmin2 = float(lam.max()) ** 2, float(lam.min()) ** 2
    kappa = 0.0 if lmax2 + lmin2 == 0.0 else lmax2 * lmin2 / (lmax2 + lmin2)
    return J, kappa


def workspace_limits(params: Params) -> tuple[float, float]:
    """(|p_mx|, |p_my|) bounds of the cable workspace, m: the platform touches the frame at (l_f - l_b) / 2."""
    return 0.5 * (params.l_fl - params.l_bl), 0.5 * (params.l_fh - params.l_bh)


#: Most grid points per axis of `workspace_indices`.
MAX_GRID = 401


def _grid_axis(name: str, values: object) -> np.ndarray:
    """A 1-D float array of 1..MAX_GRID finite positions (m), else ParameterError naming the axis."""
    try:
        a = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError(f"{name} = {values!r}: need a 1-D array of finite positions in m") from None
    if a.ndim != 1 or not 1 <= a.size <= MAX_GRID or not np.all(np.isfinite(a)):
        raise ParameterError(
            f"{name}: shape {a.shape}; need a 1-D array of 1..{MAX_GRID} finite positions in m"
            + ("" if np.all(np.isfinite(a)) else " (it holds NaN or inf)")
        )
    return a


def workspace_indices(params: Params, p_mx: np.ndarray, p_my: np.ndarray) -> dict[str, object]:
    """Appendix B over the in-plane workspace: J and kappa (eq B.4) of K_mest and K_md on the grid p_mx x p_my.

    Arrays are (len(p_my), len(p_mx)) (row i: p_my[i]); positions outside the cable workspace (the platform
    would touch or leave the frame) are NaN, as "outside" says. K_mest is eq B.1 with the position's K_z, K_a, K_b
    (`CableStiffness.K_mest`), K_md = K(p) - K(0) (`CableStiffness.K_md`, indefinite: lambda_min is its most
    negative eigenvalue). The paper's Fig. 14 (no numbers) says J_md << J_mest and kappa_md << kappa_mest. Ours,
    Table 1: J_mest = 2.088e6 at the centre, 2.05e6 .. 2.55e6 for |p_mx| <= 0.5, |p_my| <= 0.25 m (rising
    steeply near the frame's corners, where cables get short); J_md / J_mest = 3.6e-3 at POS1/POS2, < 0.1 for
    |p_mx| <= 0.5 m, up to 2 at the corners. kappa_md / kappa_mest = 0.089 at POS1/POS2 but passes 1 at
    |p_mx| ~ 0.35 m: kappa_mest ~ K_a^2 is small and the z-beta coupling in K_md grows with |p_mx|. So the
    figure's claim holds around the paper's positions, not over the whole workspace.
    """
    xs, ys = _grid_axis("p_mx", p_mx), _grid_axis("p_my", p_my)
    lim_x, lim_y = workspace_limits(params)
    shape = (ys.size, xs.size)
    out = {name: np.full(shape, np.nan) for name in ("J_mest", "kappa_mest", "J_md", "kappa_md")}
    inside = (np.abs(ys)[:, None] < lim_y) & (np.abs(xs)[None, :] < lim_x)
    for i, j in zip(*np.nonzero(inside), strict=True):
        s = stiffness_at(params, float(xs[j]), float(ys[i]))
        out["J_mest"][i, j], out["kappa_mest"][i, j] = performance_indices(s.K_mest)
        out["J_md"][i, j], out["kappa_md"][i, j] = performance_indices(s.K_md)
    return {
        "p_mx": xs,
        "p_my": ys,
        **out,
        "inside": inside,
        "outside": f"NaN where the platform would touch or leave the frame: |p_mx| >= {lim_x:.4f} m "
        f"or |p_my| >= {lim_y:.4f} m",
        "limits": {"p_mx": lim_x, "p_my": lim_y},
        "positions": {"centre": (0.0, 0.0), "POS1": PAPER_POSITIONS[1], "POS2": PAPER_POSITIONS[2]},
        "units": "J in (N/m)^2 and (N m/rad)^2 mixed, kappa likewise (eq B.4 on matrices of mixed units, as the paper)",
    }


def stiffness_table(params: Params, positions: tuple[tuple[float, float], ...] = PAPER_POSITIONS) -> str:
    """Markdown tables of the stiffness, couplings and indices at `positions` (docs/STIFFNESS.md)."""
    rows = [stiffness_at(params, px, py) for px, py in positions]
    out = [
        "| (p_mx, p_my) m | K_z N/m | K_a N m/rad | K_b N m/rad | K_za N | K_z-alpha N/rad "
        "| K_z-beta N/rad | K_alpha-beta N m/rad |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for s in rows:
        m = s.matrix
        out.append(
            f"| ({s.p_mx:+.2f}, {s.p_my:+.2f}) | {s.K_z:.3f} | {s.K_a:.4f} | {s.K_b:.3f} | {s.K_za:.1f} "
            f"| {m[0, 1]:+.3f} | {m[0, 2]:+.3f} | {m[1, 2]:+.4f} |"
        )
    out += [
        "",
        "| (p_mx, p_my) m | cable lengths m (" + ", ".join(CABLE_SETS) + ") | K_jj/K_jj,table (j = z, a, b) "
        "| J(K_mest) | kappa(K_mest) | J(K_md) | kappa(K_md) |",
        "|---|---|---|---|---|---|---|",
    ]
    for s in rows:
        J, kap = performance_indices(s.K_mest)
        Jd, kapd = performance_indices(s.K_md)
        lengths = ", ".join(f"{v:.4f}" for v in s.lengths)
        out.append(
            f"| ({s.p_mx:+.2f}, {s.p_my:+.2f}) | {lengths} | {_ratio(s)} "
            f"| {J:.6g} | {kap:.6g} | {Jd:.4g} | {kapd:.4g} |"
        )
    return "\n".join(out)


def _ratio(s: CableStiffness) -> str:
    """The three diagonal ratios K_jj / K_jj,table, one number when they agree to 1e-12."""
    r = [v / t for v, t in zip((s.K_z, s.K_a, s.K_b), s.table, strict=True)]
    if max(r) - min(r) < 1e-12:
        return f"{r[0]:.6f} (all three)"
    return ", ".join(f"{v:.6f}" for v in r)


def main() -> None:
    from umm_engine.model.params import table1

    print(stiffness_table(table1()))


if __name__ == "__main__":
    main()
