"""Evaluation: map comparison, trajectory metrics, the Freiburg relations metric."""
