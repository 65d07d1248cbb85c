"""mpc_zoo: optimal-control solvers compared on one safe trajectory-tracking problem."""

from mpc_zoo.model import Obstacle, Problem
from mpc_zoo.simulate import Rollout, simulate

__all__ = ["Obstacle", "Problem", "Rollout", "simulate"]
__version__ = "0.1.0"
