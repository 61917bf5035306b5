"""The conventional EKF-SLAM baseline (Thrun, Burgard and Fox, *Probabilistic Robotics*, 2005, ch. 10).

EKF-SLAM with known correspondences, range-bearing observations and the same state layout,
odometry model, landmark initialisation and bookkeeping as :mod:`mapping.study.landmark_slam`, whose
compiled step it shares (method ``"ekf"``): every visible landmark is added when first seen and
used in every update, like the conventional UKF, so comparing the two isolates the unscented
transform from the moving-landmark gate.

Prediction (Table 10.1, lines 3-5, with additive pose noise ``Q`` instead of a control-space
noise): ``x_r = f(x_r, u)``, ``P_rr = G P_rr G^T + Q``, ``P_rm = G P_rm`` with ``G`` the motion
Jacobian. Correction (lines 12-18, all visible landmarks at once): ``H`` the range-bearing
Jacobian on the pose and the landmark's two components, ``S = H P H^T + R``,
``K = P H^T S^-1``, ``x = x + K (z - h(x))`` with the bearing residual wrapped, ``P = P - K S K^T``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from mapping.study.landmark_slam import FilterRun, LandmarkSlam, SlamConfig, run_filter

__all__ = ["EkfSlam", "run_ekf_slam"]


class EkfSlam(LandmarkSlam):
    """Step-by-step conventional EKF-SLAM (:class:`mapping.study.landmark_slam.LandmarkSlam` with ``method="ekf"``)."""

    def __init__(
        self,
        n_landmarks: int,
        x0: NDArray[np.float64] | None = None,
        P0: NDArray[np.float64] | None = None,
        config: SlamConfig | None = None,
    ) -> None:
        super().__init__(n_landmarks, "ekf", x0=x0, P0=P0, config=config)


def run_ekf_slam(
    odometry: NDArray[np.float64],
    ranges: NDArray[np.float64],
    bearings: NDArray[np.float64],
    x0: NDArray[np.float64],
    config: SlamConfig | None = None,
    P0: NDArray[np.float64] | None = None,
) -> FilterRun:
    """Run conventional EKF-SLAM over a whole trial (see :func:`mapping.study.landmark_slam.run_filter`)."""
    return run_filter(odometry, ranges, bearings, "ekf", x0, config, P0)
