"""rehyb_torch.loggp: locally growing random trees of Gaussian processes (paper 1 Sec. III-B,
paper 3 Sec. III-B/C).  See ``docs/loggp.md``."""

from .model import LoGGP

__all__ = ["LoGGP"]
