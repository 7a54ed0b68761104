"""Differentiable layers (installed as ``e2e_segpose.layers``), on torch alone.

``WeightedPnP`` / ``weighted_pnp``: batched, differentiable weighted PnP (see ``docs/pnp.md``).
Nothing here imports the rest of ``e2e_segpose`` (the core imports this package, never the
reverse), so the folder can be lifted into any pipeline. The modules, each importing only
those listed before it:

- ``types``: ``PnPProblem`` (a batch of sanitised problems), ``SolverOptions``, ``Solution``
  and the ``Solver`` signature every backend has, ``PnPResult``;
- ``robust``: ``RobustKernel``, the Huber and Cauchy kernels and the adaptive threshold;
- ``camera``: ``transform_points``, ``project``, ``project_points`` (pinhole, OpenCV axes);
- ``so3``: ``axis_angle_to_rotation_matrix``, the exponential map;
- ``reprojection``: the weighted reprojection objective: residuals, Jacobians, exact Hessian,
  the retraction;
- ``epnp``: batched weighted EPnP, the initial pose;
- ``lm``: batched Levenberg-Marquardt and ``solve_native``, the ``"native"`` backend;
- ``theseus_backend``: ``solve_theseus``, the ``"theseus"`` backend (theseus is optional and
  imported on first use);
- ``pnp``: ``weighted_pnp`` and ``WeightedPnP``: input checks, degenerate problems, the
  ``BACKENDS`` table, the implicit gradient;
- ``pose_kl``: ``pose_kl_loss``, the negative log-likelihood of the true pose under the
  distribution the cost defines (Monte-Carlo or Laplace log-partition), and ``pose_energy``;
- ``synthetic``: random problems with known poses, for tests, benchmarks and examples.
"""

from .pnp import BACKENDS, WeightedPnP, weighted_pnp
from .pose_kl import PoseKL, pose_energy, pose_kl_loss
from .robust import RobustKernel
from .types import PnPProblem, PnPResult

__all__ = [
    "BACKENDS",
    "PnPProblem",
    "PnPResult",
    "PoseKL",
    "RobustKernel",
    "WeightedPnP",
    "pose_energy",
    "pose_kl_loss",
    "weighted_pnp",
]
