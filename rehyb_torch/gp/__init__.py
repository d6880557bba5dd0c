"""rehyb_torch.gp: exact Gaussian-process regression core.

The floor of every GP model in the package: the squared-exponential ARD kernel (paper 1 eq. (2);
function and module), bounded hyperparameters (``constraints``), the Cholesky with bounded jitter
and the input validator (``numerics``), RPROP (eq. (8)), exact GP posterior (eqs. (4)-(5)), log marginal
likelihood (eq. (3)) with its analytic gradient (eq. (7)), hyperparameter fitting (L-BFGS, Adam,
RPROP), and the uniform error bound of paper 3 eqs. (9)-(12). See ``docs/gp.md``.
"""

from .bounds import UniformErrorBound, sample_lipschitz_bound
from .constraints import Interval, Positive, register_constraint
from .exact import ExactGP, MeanFunction
from .kernels import SEARDKernel, StationaryKernel, se_ard_kernel
from .numerics import CholeskyError, NumericalWarning, check_matrix, psd_cholesky
from .objective import lml_from_factor, lml_gradient_terms
from .optim import FitResult, RPROPState, fit_hyperparameters, rprop_step

__all__ = ["se_ard_kernel", "SEARDKernel", "StationaryKernel", "ExactGP", "MeanFunction", "psd_cholesky",
           "check_matrix", "Positive", "Interval", "register_constraint", "CholeskyError", "NumericalWarning",
           "lml_from_factor", "lml_gradient_terms", "fit_hyperparameters", "FitResult", "rprop_step", "RPROPState",
           "UniformErrorBound", "sample_lipschitz_bound"]
