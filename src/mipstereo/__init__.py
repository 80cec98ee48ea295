"""mipstereo: movement-induced Gaussian-process priors for temporally consistent deep stereo."""

__version__ = "0.1.0"
