"""Workflows: the recipes that chain the layers (onboarding, capture, estimation, evaluation, demo)."""
