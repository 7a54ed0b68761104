"""Differentiable layers (installed as ``e2e_segpose.layers``).

``WeightedPnP`` / ``weighted_pnp``: batched, differentiable weighted PnP (see ``docs/pnp.md``).
"""

from .pnp import PnPResult, WeightedPnP, weighted_pnp

__all__ = ["PnPResult", "WeightedPnP", "weighted_pnp"]
