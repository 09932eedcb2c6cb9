"""Appendix B over the workspace (umm_engine/model/stiffness.py `workspace_indices`): J and kappa, eq B.4."""

from __future__ import annotations

import math

import numpy as np
import pytest

from umm_engine.model.params import ParameterError, table1
from umm_engine.model.stiffness import PAPER_POSITIONS, workspace_indices, workspace_limits

P = table1()
DX0, DY0 = (
    1.58 - 0.1825,
    0.5 - 0.048,
)  # every cable's in-plane legs at the centre (tests/engine/model/test_stiffness.py)
L0 = math.hypot(DX0, DY0)


def _eq_b4(lam: np.ndarray) -> tuple[float, float]:
    """J and kappa from eigenvalues, written out again (eq B.4)."""
    lam = np.sort(np.real(lam))
    hi, lo = lam[-1] ** 2, lam[0] ** 2
    return float(np.sum(lam**2)), float(hi * lo / (hi + lo)) if hi + lo else 0.0


def _hand_K(p_mx: float, p_my: float) -> np.ndarray:
    """The normalised string-model stiffness on [p_mz, alpha, beta] from the Table 1 geometry, by hand."""
    K = np.zeros((3, 3))
    for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
        x_i, y_i = sx * 0.1825, sy * 0.048
        L = math.hypot(sx * 1.58 - (p_mx + x_i), sy * 0.5 - (p_my + y_i))
        a = np.array([1.0, y_i, -x_i])
        K += np.outer(a, a) / L
    K0 = 4 * np.diag([1.0, 0.048**2, 0.1825**2]) / L0
    d = np.sqrt(np.array([1250.0, 145.0, 710.0]) / np.diag(K0))
    return d[:, None] * K * d[None, :]


def test_indices_match_an_independent_eigenvalue_computation() -> None:
    xs = np.array([-1.2, -0.1, 0.0, 0.3, 1.0])
    ys = np.array([-0.4, -0.05, 0.0, 0.05, 0.2])
    d = workspace_indices(P, xs, ys)
    assert d["J_mest"].shape == (5, 5) and bool(np.all(d["inside"]))
    for i, py in enumerate(ys):
        for j, px in enumerate(xs):
            K = _hand_K(float(px), float(py))
            K_mest = np.array([[K[0, 0], 0, 0], [100.0, K[1, 1], 0], [0, 0, K[2, 2]]])  # eq B.1, lower triangular
            K_md = K - np.diag([1250.0, 145.0, 710.0])
            J, kap = _eq_b4(np.linalg.eigvals(K_mest))
            Jd, kapd = _eq_b4(np.linalg.eigvals(K_md))
            assert d["J_mest"][i, j] == pytest.approx(J, rel=1e-11)
            assert d["kappa_mest"][i, j] == pytest.approx(kap, rel=1e-11)
            assert d["J_md"][i, j] == pytest.approx(Jd, rel=1e-8, abs=1e-6)
            assert d["kappa_md"][i, j] == pytest.approx(kapd, rel=1e-8, abs=1e-6)
    # the centre: Table 1 exactly, no position-induced stiffness
    assert d["J_mest"][2, 2] == pytest.approx(1250.0**2 + 145.0**2 + 710.0**2, rel=1e-14)
    assert d["J_md"][2, 2] == pytest.approx(0.0, abs=1e-12)


def test_geometry_is_symmetric_so_are_the_maps() -> None:
    # the frame corners and the platform's attachments are mirror-symmetric in x and in y (Table 1)
    assert P.r_p01[0] == -P.r_p02[0] and P.r_s0[0] == 0.0
    xs, ys = np.linspace(-1.5, 1.5, 31), np.linspace(-0.48, 0.48, 25)
    d = workspace_indices(P, xs, ys)
    for key in ("J_mest", "kappa_mest", "J_md", "kappa_md"):
        z = d[key]
        assert np.array_equal(np.isnan(z), np.isnan(z[::-1, :]))
        np.testing.assert_allclose(z, z[::-1, :], rtol=1e-9, atol=1e-9)  # p_my -> -p_my
        np.testing.assert_allclose(z, z[:, ::-1], rtol=1e-9, atol=1e-9)  # p_mx -> -p_mx


def test_outside_the_workspace_is_nan_and_named() -> None:
    lim_x, lim_y = workspace_limits(P)
    assert (lim_x, lim_y) == pytest.approx((1.3975, 0.452))
    xs = np.array([-1.5, -lim_x, -1.39, 0.0, 1.39, lim_x])
    ys = np.array([-lim_y, 0.0, 0.45, 0.5])
    d = workspace_indices(P, xs, ys)
    expect = (np.abs(ys)[:, None] < lim_y) & (np.abs(xs)[None, :] < lim_x)
    assert np.array_equal(d["inside"], expect)
    for key in ("J_mest", "kappa_mest", "J_md", "kappa_md"):
        assert np.array_equal(np.isnan(d[key]), ~expect)
    assert "p_mx" in d["outside"] and "1.3975" in d["outside"] and "0.4520" in d["outside"]
    assert d["positions"]["POS1"] == PAPER_POSITIONS[1] and d["positions"]["POS2"] == PAPER_POSITIONS[2]


def test_fig14_claim_near_the_papers_positions() -> None:
    # J_md << J_mest and kappa_md << kappa_mest (Fig. 14) where the paper ran (Sec. 4.3); J_md grows off-centre
    d = workspace_indices(P, np.array([-0.1, 0.0, 0.5, 1.2]), np.array([-0.05, 0.0, 0.05]))
    r = d["J_md"] / d["J_mest"]
    rk = d["kappa_md"] / d["kappa_mest"]
    assert r[0, 0] == pytest.approx(r[2, 0], rel=1e-12) and r[0, 0] < 5e-3 and rk[0, 0] < 0.1  # POS2, POS1
    assert r[1, 2] < r[1, 3] < 1.0  # larger further along the frame


@pytest.mark.parametrize(
    ("xs", "ys", "field"),
    [
        (np.array([]), np.zeros(2), "p_mx"),
        (np.zeros(2), np.array([0.0, math.nan]), "p_my"),
        (np.zeros((2, 2)), np.zeros(2), "p_mx"),
        (np.zeros(402), np.zeros(2), "p_mx"),
        (np.zeros(2), ["a", "b"], "p_my"),
    ],
)
def test_bad_grids_name_the_axis(xs, ys, field: str) -> None:
    with pytest.raises(ParameterError, match=field):
        workspace_indices(P, xs, ys)
