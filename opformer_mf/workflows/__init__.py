"""Workflows: the recipes that chain the layers, one per command (onboard, capture, cad templates, estimate, bop synth
and evaluation, bop_run, demo)."""
