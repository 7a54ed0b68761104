"""Differentiable layers (installed as ``e2e_segpose.layers``)."""
