"""Figures, videos and the benchmark report."""
