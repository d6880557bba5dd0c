"""rehyb_torch.loggp: locally growing random trees of Gaussian processes (paper 1 Sec. III-B,
paper 3 Sec. III-B/C).  See ``docs/loggp.md``.

* :class:`LoGGP` -- the model (rank-one leaf updates, eq. (6) routing, RPROP step, MoE/gPoE,
  error bound, leaf export/import, restricted prediction); :class:`HyperAdaptation` -- the
  settings of its online hyperparameter step.
* :class:`BlasThreadLimit` -- context manager pinning numpy's/scipy's OpenBLAS to one thread.
* :class:`.tree.TreeStructure` + :mod:`.leaf` (``GPHyper``, ``LeafGP``, ``aggregate``) -- the same
  routing with movable leaves, the parts ``rehyb_torch.networked.NetworkedLoGGP`` is built from.
* :mod:`rehyb_torch.loggp.data` -- ``TwoLinkResidualStream``, the 7-D two-link residual stream,
  and ``MujocoResidualStream`` (residual streams of MuJoCo models: gymnasium's 7-DoF pusher arm,
  the project's exo_arm and two_link_arm MJCF), used by the tests and ``benchmarks/loggp.py``.
"""

from ._backend import BlasThreadLimit
from .hyper import HyperAdaptation
from .model import LoGGP

__all__ = ["BlasThreadLimit", "HyperAdaptation", "LoGGP"]
