"""Scoring against the simulation's truth: flights, tracking, the paper's experiments and their figures (docs/evaluation.md)."""
