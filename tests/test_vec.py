"""swabd/core/vec.py: numpy's answers for small vectors, edge cases included."""

from __future__ import annotations

import math

import numpy as np
import pytest

from swabd.core import vec

NAN, INF = math.nan, math.inf
VECTORS = [
    np.zeros(3),
    np.array([1.0, -2.0, 3.5]),
    np.array([NAN, 0.0, 0.0]),
    np.array([0.0, INF, 0.0]),
    np.array([0.0, 0.0, -INF]),
    np.array([1e-300, -1e300, 7.0]),
    np.array([-0.0, 0.0, -0.0]),
    np.array([[1.0, NAN], [2.0, 3.0]]),  # not a vector: the same answer all the same
    np.array([1, 2, 3]),  # integers
    np.zeros(0),
]


@pytest.mark.parametrize("v", VECTORS, ids=range(len(VECTORS)))
def test_all_finite_is_numpys(v: np.ndarray) -> None:
    assert vec.all_finite(v) is bool(np.isfinite(v).all())


def test_norm_is_numpys_bit_for_bit() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20000):
        v = rng.normal(0.0, 10.0 ** rng.uniform(-8, 8), 3)
        assert vec.norm(v) == float(np.linalg.norm(v))
    for v in (np.array([NAN, 1.0, 0.0]), np.array([INF, 1.0, 0.0]), np.zeros(3)):
        a, b = vec.norm(v), float(np.linalg.norm(v))
        assert a == b or (math.isnan(a) and math.isnan(b))


@pytest.mark.parametrize(
    ("a", "b"),
    [
        (np.array([1.0, 2.0, 3.0]), np.array([1.0, 2.0, 3.0])),
        (np.array([1.0, 2.0, 3.0]), np.array([1.0, 2.0, 3.5])),
        (np.array([NAN, 2.0, 3.0]), np.array([NAN, 2.0, 3.0])),  # NaN equals nothing
        (np.array([0.0, -0.0]), np.array([-0.0, 0.0])),
        (np.array([1.0, 2.0]), np.array([1.0, 2.0, 3.0])),  # shapes differ
        (np.array([[1.0, 2.0]]), np.array([1.0, 2.0])),
        (np.array([1, 2]), np.array([1.0, 2.0])),
    ],
)
def test_equal_is_array_equal(a: np.ndarray, b: np.ndarray) -> None:
    assert vec.equal(a, b) is bool(np.array_equal(a, b))
    assert vec.equal(a, a) is bool(np.array_equal(a, a))


def test_norm3_is_numpys_bit_for_bit() -> None:
    rng = np.random.default_rng(1)
    for _ in range(20000):
        v = rng.normal(0.0, 10.0 ** rng.uniform(-8, 8), 3)
        assert vec.norm3(*v.tolist()) == float(np.linalg.norm(v))
    for v in (np.array([NAN, 1.0, 0.0]), np.array([INF, 1.0, 0.0]), np.array([-0.0, 0.0, 0.0])):
        a, b = vec.norm3(*v.tolist()), float(np.linalg.norm(v))
        assert a == b or (math.isnan(a) and math.isnan(b))
