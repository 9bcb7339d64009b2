"""Synthetic posed scenes for training and evaluating matchers."""
