"""rehyb_torch.lagrangian: physically consistent Lagrangian-Gaussian Process (paper 4).

See ``docs/lagrangian.md``. Main entry point: :class:`LagrangianGP`.
"""

from rehyb_torch.lagrangian.baselines import DeLaNBaseline, IndependentJointGP, NominalModel
from rehyb_torch.lagrangian.experiment import (
    LINK_READINGS,
    RK4Env,
    TwoLinkArm,
    ZeroTorque,
    make_paper_dataset,
    paper_true_arm,
    rk4,
    sinusoid_reference,
    state_trajectory,
    two_link_params,
)
from rehyb_torch.lagrangian.model import HYPER_NAMES, LagrangianGP
from rehyb_torch.lagrangian.operators import (
    elastic_kernel,
    gravity_kernel,
    kinetic_kernel,
    lagrangian_operator,
    torque_kernel,
)
from rehyb_torch.lagrangian.priors import LagrangianPrior, TwoLinkPrior, ZeroPrior, christoffel_coriolis

__all__ = ["LagrangianGP", "HYPER_NAMES", "LagrangianPrior", "TwoLinkPrior", "ZeroPrior", "christoffel_coriolis",
           "kinetic_kernel", "gravity_kernel", "elastic_kernel", "lagrangian_operator", "torque_kernel",
           "make_paper_dataset", "two_link_params", "LINK_READINGS", "paper_true_arm", "TwoLinkArm", "rk4", "RK4Env",
           "ZeroTorque", "state_trajectory", "sinusoid_reference", "NominalModel", "IndependentJointGP",
           "DeLaNBaseline"]
