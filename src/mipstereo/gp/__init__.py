"""The temporal GP of the paper (eqs. ``gp``, ``gp-regression``, ``timekernel``, ``gyrokernel``), pure torch.

Kernels with closed and state-space forms (:mod:`.kernels`), exact linear-time inference
(:mod:`.statespace`: the one shared-gain RTS smoother and fixed-lag smoother), the modes of the
posterior (:mod:`.methods`), the dense O(N³) reference (:mod:`.dense`) and hyperparameter fitting (:mod:`.fit`).
Imports nothing from the vision code.
"""

from .dense import dense_posterior, pairwise_distance
from .fit import fit_prior
from .kernels import PUBLISHED_HYPERPARAMETERS, GPPrior, Kernel, Matern32, Product
from .methods import METHODS, Method
from .prior_file import load_prior_file as load_prior_file
from .prior_file import save_prior_file as save_prior_file
from .statespace import StreamingFilter, log_marginal_likelihood, posterior

__all__ = [
    "Matern32",
    "Product",
    "Kernel",
    "GPPrior",
    "PUBLISHED_HYPERPARAMETERS",
    "posterior",
    "dense_posterior",
    "pairwise_distance",
    "StreamingFilter",
    "log_marginal_likelihood",
    "fit_prior",
    "METHODS",
    "Method",
]
