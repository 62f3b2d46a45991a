"""Offline analysis: workspace maps and, later, recordings (paper sections V and VI)."""
