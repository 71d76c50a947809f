"""Synthetic data with known truth, made from the same models the estimator uses."""
