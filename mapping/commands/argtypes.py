"""argparse value types shared by the commands: each rejects a bad value with its allowed range."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


def positive_int(text: str) -> int:
    """A whole number >= 1."""
    return _int_at_least(text, 1)


def nonneg_int(text: str) -> int:
    """A whole number >= 0."""
    return _int_at_least(text, 0)


def _int_at_least(text: str, low: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= {low}, got {text!r}") from None
    if value < low:
        raise argparse.ArgumentTypeError(f"expected a whole number >= {low}, got {value}")
    return value


def float_in(low: float, high: float, low_open: bool = False) -> Callable[[str], float]:
    """A parser for a finite number in ``[low, high]`` (or ``(low, high]`` with ``low_open``)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        ok = math.isfinite(value) and (value > low if low_open else value >= low) and value <= high
        if not ok:
            left = "(" if low_open else "["
            raise argparse.ArgumentTypeError(f"expected a number in {left}{low:g}, {high:g}], got {text}")
        return value

    return parse


def add_bag_arguments(parser: argparse.ArgumentParser) -> None:
    """The ROS bag reading options (``map-log`` on a bag; see :mod:`mapping.sources.rosbag`)."""
    group = parser.add_argument_group("ROS bags (a .bag, .mcap or .db3 file, or a ROS 2 bag folder)")
    group.add_argument("--scan-topic", default=None, help="the LaserScan topic (needed when the bag holds several)")
    group.add_argument(
        "--odom-topic", default=None, help="take the motion from this nav_msgs/Odometry topic instead of /tf"
    )
    group.add_argument("--odom-frame", default="odom", help="the odometry frame of the /tf transforms odom -> base")
