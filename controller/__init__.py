"""The controller: Algorithm 1 of the paper and its baselines (pure), and its loop."""

from controller.compensator import Compensator, CompensatorConfig, Scheme, sgn, sigma1
from controller.reference_filter import ReferenceFilter

__all__ = ["Compensator", "CompensatorConfig", "ReferenceFilter", "Scheme", "sgn", "sigma1"]
