"""Rollout, objective and search for the barrel-cover controllers (the tuning layer)."""

from tuner.gains import PAPER_EXPERIMENT_GAINS, PAPER_SIMULATION_GAINS
from tuner.simulate import GradientResult, SimulationResult, gradient, simulate, simulate_many

__all__ = [
    "PAPER_EXPERIMENT_GAINS",
    "PAPER_SIMULATION_GAINS",
    "GradientResult",
    "SimulationResult",
    "gradient",
    "simulate",
    "simulate_many",
]
