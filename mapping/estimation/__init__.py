"""The estimators: UKF, gates, scan pose filter, occupancy grid, mapper, scan matching. No input/output."""
