"""The SE(2) home (bridge.model.se2): closed forms, the scalar wrap, and the shared formulas giving
the same numbers on floats, numpy arrays and CasADi symbols."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bridge.model.se2 import (
    arc_coefficients,
    compose,
    compose_terms,
    exp_terms,
    relative,
    se2_exp,
    se2_log,
    wrap_angle,
    wrap_scalar,
)


def test_wrap_scalar_is_wrap_angle_bit_for_bit() -> None:
    rng = np.random.default_rng(1)
    values = np.concatenate([rng.uniform(-50, 50, 2000), [0.0, math.pi, -math.pi, 3 * math.pi, -1e-300]])
    got = np.array([wrap_scalar(float(a)) for a in values])
    np.testing.assert_array_equal(got, wrap_angle(values))
    assert isinstance(wrap_scalar(7.0), float)
    assert wrap_scalar(math.pi) == -math.pi and wrap_scalar(-math.pi) == -math.pi  # [−π, π)
    assert wrap_scalar(-7 * math.pi / 2) == pytest.approx(math.pi / 2)


def test_exp_closed_form() -> None:
    # A quarter circle of radius 2 to the left: (2, 2, π/2); a straight line; a spin in place.
    zeta = np.array([[math.pi, 0.0, math.pi / 2], [1.5, -0.5, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(se2_exp(zeta), [[2.0, 2.0, math.pi / 2], [1.5, -0.5, 0.0], [0.0, 0.0, 1.0]],
                               atol=1e-12)
    s, c = arc_coefficients(np.array([0.0, 1e-12, math.pi]))
    np.testing.assert_allclose(s, [1.0, 1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(c, [0.0, 5e-13, 2.0 / math.pi], atol=1e-15)


def test_arc_coefficient_keeps_full_precision_at_small_angles() -> None:
    # (1 − cos θ)/θ against its series θ/2 − θ³/24 + θ⁵/720 (exact to float64 for |θ| < 1e-3): the
    # naive form returns 0 below ~1.5e-8 rad and loses about half its digits near 1e-6.
    th = np.array([-3e-6, -1e-6, -2e-8, 1.0000001e-9, 5e-9, 1e-8, 3e-8, 1e-7, 9.99e-7, 1e-6, 1e-4, 1e-3])
    series = th / 2.0 - th**3 / 24.0 + th**5 / 720.0
    _, c = arc_coefficients(th)
    np.testing.assert_allclose(c, series, rtol=1e-14, atol=0.0)
    naive = (1.0 - np.cos(th)) / th  # what the formula was: it fails the same bound by far
    assert np.max(np.abs(naive / series - 1.0)) > 1e-3
    # Larger angles: the identity 2·sin²(θ/2) = 1 − cos θ, no cancellation there.
    big = np.array([0.1, 1.0, -2.5, math.pi, 3.0])
    np.testing.assert_allclose(arc_coefficients(big)[1], (1.0 - np.cos(big)) / big, rtol=1e-13)
    # And the exponential built on it: a 1e-8 rad arc of 1 m bends the end sideways by θ/2 · 1 m.
    np.testing.assert_allclose(se2_exp(np.array([1.0, 0.0, 1e-8]))[1], 5e-9, rtol=1e-12)


def test_log_inverts_exp() -> None:
    rng = np.random.default_rng(2)
    zeta = np.column_stack([rng.uniform(-3, 3, 200), rng.uniform(-3, 3, 200), rng.uniform(-3, 3, 200)])
    np.testing.assert_allclose(se2_log(se2_exp(zeta)), zeta, atol=1e-9)


def test_compose_terms_on_floats_matches_compose() -> None:
    pose = np.array([1.0, -2.0, 0.7])
    rel = np.array([0.3, 0.4, -0.2])
    x, y = compose_terms(1.0, -2.0, math.cos(0.7), math.sin(0.7), 0.3, 0.4)
    np.testing.assert_allclose([x, y], compose(pose, rel)[:2], rtol=0, atol=1e-15)
    np.testing.assert_allclose(compose(compose(pose, rel), relative(compose(pose, rel), pose)), pose, atol=1e-12)


def test_shared_formulas_on_casadi_symbols() -> None:
    ca = pytest.importorskip("casadi")
    px, py, th, qx, qy = (ca.SX.sym(n) for n in ("px", "py", "th", "qx", "qy"))
    cx, cy = compose_terms(px, py, ca.cos(th), ca.sin(th), qx, qy)
    zx, zy, w = ca.SX.sym("zx"), ca.SX.sym("zy"), ca.SX.sym("w")
    ex, ey = exp_terms(zx, zy, ca.sin(w) / w, (1 - ca.cos(w)) / w)
    f = ca.Function("f", [px, py, th, qx, qy, zx, zy, w], [cx, cy, ex, ey])
    got = [float(v) for v in f(1.0, -2.0, 0.7, 0.3, 0.4, 1.2, -0.3, 0.9)]
    np.testing.assert_allclose(got[:2], compose(np.array([1.0, -2.0, 0.7]), np.array([0.3, 0.4, 0.0]))[:2], atol=1e-12)
    np.testing.assert_allclose(got[2:], se2_exp(np.array([1.2, -0.3, 0.9]))[:2], atol=1e-12)
