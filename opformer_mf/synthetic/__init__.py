"""Synthetic data: procedural objects, captures and orbits rendered by the project's renderer, BOP test sets."""
