"""Tests of mapping.gate: the paper's Euclidean test and the dense-scan gates."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from floorplans.errors import ConfigError
from mapping import gate
from mapping.gate import (
    default_epsilon,
    euclidean_landmark_test,
    law_of_cosines_distance,
)

finite = dict(allow_nan=False, allow_infinity=False)


@settings(max_examples=200, deadline=None)
@given(
    robot=st.tuples(st.floats(-20, 20, **finite), st.floats(-20, 20, **finite)),
    heading=st.floats(-np.pi, np.pi, **finite),
    step=st.floats(0.0, 2.0, **finite),
    landmark=st.tuples(st.floats(-20, 20, **finite), st.floats(-20, 20, **finite)),
)
def test_law_of_cosines_equals_direct_geometry(robot, heading, step, landmark):
    r0 = np.array(robot)
    r1 = r0 + step * np.array([np.cos(heading), np.sin(heading)])
    lm = np.array(landmark)
    d_k = np.hypot(*(lm - r0))
    bearing = np.arctan2(lm[1] - r0[1], lm[0] - r0[0])
    alpha = bearing - heading
    d_hat = law_of_cosines_distance(d_k, step, alpha)
    assert d_hat == pytest.approx(np.hypot(*(lm - r1)), abs=1e-9)


def test_euclidean_test_keeps_static_and_flags_mover():
    # Robot at origin moves 1 m along x; landmark at (3, 4): d_k = 5, d_hat = sqrt(4 + 16).
    d_k = np.array([5.0, 5.0, np.nan])
    alpha = np.array([np.arctan2(4, 3)] * 3)
    d_next = np.array([np.sqrt(20.0) + 0.05, np.sqrt(20.0) + 0.2, 3.0])
    keep = euclidean_landmark_test(d_k, d_next, 1.0, alpha, epsilon=0.1)
    assert keep.tolist() == [True, False, False]


def test_default_epsilon_authors_value():
    assert default_epsilon(0.01, 0.02) == pytest.approx(0.08621, abs=1e-4)
    with pytest.raises(ConfigError):
        default_epsilon(-0.01, 0.02)


def test_label_constants():
    assert (gate.STATIC, gate.MOVING, gate.UNCONFIRMED, gate.NO_RETURN) == (0, 1, 2, 3)
    assert gate.GATES == ("none", "euclidean", "adaptive")
