"""Out-of-plane stiffness from the cable geometry (umm_engine/model/stiffness.py, docs/STIFFNESS.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from umm_engine.model.dynamics import Model
from umm_engine.model.effects.plant import PlantEffects
from umm_engine.model.params import table1
from umm_engine.model.stiffness import (
    CABLE_SETS,
    main,
    params_at,
    performance_indices,
    stiffness_at,
)

P = table1()
# Hand geometry (Table 1): frame half sizes 1.58 x 0.5 m, platform corner half sizes 0.1825 x 0.048 m.
DX0, DY0 = 1.58 - 0.1825, 0.5 - 0.048  # 1.3975, 0.452 m: every cable's in-plane legs at the centre
L0 = math.hypot(DX0, DY0)


def test_centre_reproduces_table1_exactly():
    s = stiffness_at(P, 0.0, 0.0)
    assert (s.K_z, s.K_a, s.K_b, s.K_za) == (1250.0, 145.0, 710.0, 100.0)
    assert np.array_equal(s.matrix, np.diag([1250.0, 145.0, 710.0]))
    assert np.array_equal(s.coupling, np.zeros((3, 3)))
    assert s.lengths == pytest.approx((L0,) * 4, abs=1e-12)
    q = params_at(P, 0.0, 0.0)
    assert (q.K_z, q.K_a, q.K_b, q.K_za, q.p_mx, q.p_my) == (1250.0, 145.0, 710.0, 100.0, 0.0, 0.0)


def test_params_at_sets_position_and_stiffness_only():
    s = stiffness_at(P, -0.1, 0.05)
    q = params_at(P, -0.1, 0.05)
    assert (q.K_z, q.K_a, q.K_b, q.p_mx, q.p_my) == (s.K_z, s.K_a, s.K_b, -0.1, 0.05)
    assert q.K_za == P.K_za and q.m_s == P.m_s and q.B_z == P.B_z and q.l_fl == P.l_fl


def test_mirror_positions_give_equal_diagonal_stiffness():
    a, b = stiffness_at(P, -0.1, 0.05), stiffness_at(P, -0.1, -0.05)  # mirror images in y
    c = stiffness_at(P, 0.1, 0.05)  # mirror of a in x
    for other in (b, c):
        assert np.diag(other.matrix) == pytest.approx(np.diag(a.matrix), rel=1e-13)
    # y-mirror flips the z-alpha and alpha-beta couplings, keeps z-beta; x-mirror flips z-beta and alpha-beta.
    assert b.matrix[0, 1] == pytest.approx(-a.matrix[0, 1], rel=1e-12)
    assert b.matrix[1, 2] == pytest.approx(-a.matrix[1, 2], rel=1e-12)
    assert b.matrix[0, 2] == pytest.approx(a.matrix[0, 2], rel=1e-12)
    assert c.matrix[0, 2] == pytest.approx(-a.matrix[0, 2], rel=1e-12)
    assert c.matrix[1, 2] == pytest.approx(-a.matrix[1, 2], rel=1e-12)
    assert c.matrix[0, 1] == pytest.approx(a.matrix[0, 1], rel=1e-12)
    # the pos1 / pos2 cable lengths are swapped upper <-> lower
    assert b.lengths == pytest.approx((a.lengths[3], a.lengths[2], a.lengths[1], a.lengths[0]), rel=1e-14)


def test_sideways_move_raises_stiffness_as_t_over_l_predicts():
    # Platform 0.1 m towards the left side: left cables shorter, right cables longer.
    L_left, L_right = math.hypot(DX0 - 0.1, DY0), math.hypot(DX0 + 0.1, DY0)
    ratio = (1 / L_left + 1 / L_right) / (2 / L0)  # mean of T/L over the sets, relative to the centre
    assert ratio > 1.0  # 1/L is convex along the cable's long leg
    s = stiffness_at(P, -0.1, 0.0)
    assert s.lengths == pytest.approx((L_left, L_right, L_right, L_left), rel=1e-14)
    assert s.K_z == pytest.approx(1250.0 * ratio, rel=1e-13)
    assert s.K_a == pytest.approx(145.0 * ratio, rel=1e-13)  # corner attachments: y_i^2 equal for all
    assert s.K_b == pytest.approx(710.0 * ratio, rel=1e-13)
    # z-beta coupling: sum k_i (-x_i) scaled by sqrt(K_z K_b)/sqrt(g_zz g_bb) at the centre
    k_zb = math.sqrt(1250.0 * 710.0) * (L0 / 2) * (1 / L_left - 1 / L_right)
    assert s.matrix[0, 2] == pytest.approx(k_zb, rel=1e-12)
    assert s.matrix[0, 1] == pytest.approx(0.0, abs=1e-9) and s.matrix[1, 2] == pytest.approx(0.0, abs=1e-9)


def test_vertical_move_lowers_stiffness_as_t_over_l_predicts():
    # 0.05 m up: upper cables' vertical leg 0.402 m, lower 0.502 m; 1/hypot(a, b) is concave in b for b < a/sqrt 2.
    L_up, L_low = math.hypot(DX0, DY0 - 0.05), math.hypot(DX0, DY0 + 0.05)
    ratio = (1 / L_up + 1 / L_low) / (2 / L0)
    assert ratio < 1.0
    s = stiffness_at(P, 0.0, 0.05)
    assert s.K_z == pytest.approx(1250.0 * ratio, rel=1e-13)
    k_za = math.sqrt(1250.0 * 145.0) * (L0 / 2) * (1 / L_up - 1 / L_low)  # upper (y_i > 0) stiffer
    assert s.matrix[0, 1] == pytest.approx(k_za, rel=1e-12) and k_za > 0


def test_one_cable_set_by_hand_at_pos1():
    s = stiffness_at(P, -0.1, 0.05)
    # lower-left: frame corner (-1.58, -0.5), attachment (-0.1 - 0.1825, 0.05 - 0.048)
    assert CABLE_SETS[0] == "lower-left"
    assert s.lengths[0] == pytest.approx(math.hypot(-1.58 + 0.2825, -0.5 - 0.002), rel=1e-14)
    # upper-right: frame corner (1.58, 0.5), attachment (-0.1 + 0.1825, 0.05 + 0.048)
    assert s.lengths[2] == pytest.approx(math.hypot(1.58 - 0.0825, 0.5 - 0.098), rel=1e-14)


@pytest.mark.parametrize("pos", [(0.0, 0.0), (-0.1, 0.05), (-0.1, -0.05), (1.2, -0.4), (-1.3, 0.4)])
def test_matrix_symmetric_positive_definite(pos):
    s = stiffness_at(P, *pos)
    assert np.array_equal(s.matrix, s.matrix.T)
    assert np.all(np.linalg.eigvalsh(s.matrix) > 0.0)
    assert np.all(np.linalg.eigvalsh(s.geometric) > 0.0)
    assert not s.matrix.flags.writeable


def test_performance_indices_match_direct_eigenvalues():
    K = stiffness_at(P, 0.0, 0.0).K_mest  # lower triangular: eigenvalues are the diagonal
    J, kappa = performance_indices(K)
    assert J == pytest.approx(1250.0**2 + 145.0**2 + 710.0**2, rel=1e-14)
    assert kappa == pytest.approx(1250.0**2 * 145.0**2 / (1250.0**2 + 145.0**2), rel=1e-14)
    for pos in [(-0.1, 0.05), (-0.1, -0.05)]:
        s = stiffness_at(P, *pos)
        for M in (s.matrix, s.K_plant, s.K_md):
            lam = np.linalg.eig(M)[0]
            assert np.max(np.abs(lam.imag)) < 1e-9
            lam = lam.real
            J, kappa = performance_indices(M)
            assert J == pytest.approx(float(np.sum(lam**2)), rel=1e-12)
            hi, lo = lam.max() ** 2, lam.min() ** 2
            assert kappa == pytest.approx(hi * lo / (hi + lo), rel=1e-12)
    assert performance_indices(np.zeros((3, 3))) == (0.0, 0.0)


def test_performance_indices_reject_bad_matrices():
    with pytest.raises(ValueError, match="square"):
        performance_indices(np.ones((2, 3)))
    with pytest.raises(ValueError, match="complex"):
        performance_indices(np.array([[0.0, -1.0], [1.0, 0.0]]))


@pytest.mark.parametrize(
    ("pos", "field", "text"),
    [
        ((1.4, 0.0), "p_mx", "1.4"),
        ((-1.3975, 0.0), "p_mx", "-1.3975"),
        ((0.0, 0.452), "p_my", "0.452"),
        ((0.0, -0.6), "p_my", "-0.6"),
        ((math.nan, 0.0), "p_mx", "nan"),
        ((0.0, math.inf), "p_my", "inf"),
    ],
)
def test_positions_outside_the_frame_raise(pos, field, text):
    with pytest.raises(ValueError, match=field) as err:
        stiffness_at(P, *pos)
    assert text in str(err.value)
    with pytest.raises(ValueError, match=field):
        params_at(P, *pos)


def test_coupling_effect_adds_minus_k_q_to_rows_1_to_3():
    s = stiffness_at(P, -0.1, 0.05)
    eff = s.effect()
    assert isinstance(eff, PlantEffects) and not eff.active
    K6 = eff.K
    assert np.array_equal(K6[:3, :3], s.coupling) and not np.any(K6[3:, :]) and not np.any(K6[:, 3:])
    x = np.zeros(12)
    x[[0, 2, 4]] = [1e-3, 2e-3, -1e-3]
    force = -K6 @ x[0::2]  # right-hand side: K q stands on the left
    assert force[:3] == pytest.approx(-s.coupling @ [1e-3, 2e-3, -1e-3], rel=1e-14)
    # in the plant: the acceleration difference is M^-1 (-K_c q), on the compiled path
    plain, coupled = Model(params_at(P, -0.1, 0.05)), Model(params_at(P, -0.1, 0.05), effects=eff)
    assert coupled.compiled
    dd = coupled.rhs(0.0, x, np.zeros(3))[1::2] - plain.rhs(0.0, x, np.zeros(3))[1::2]
    M = plain.mass_matrix(x[0::2])
    assert dd == pytest.approx(np.linalg.solve(M, force), rel=1e-9, abs=1e-15)


def test_printed_table(capsys):
    main()
    out = capsys.readouterr().out
    assert "| (+0.00, +0.00) | 1250.000 | 145.0000 | 710.000 | 100.0 |" in out
    assert "(-0.10, +0.05)" in out and "(-0.10, -0.05)" in out
