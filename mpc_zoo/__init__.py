"""mpc_zoo: optimal-control solvers compared on one safe trajectory-tracking problem,
and on a suite of variations of it (``mpc_zoo.scenarios``).

Importing the package loads numpy and the standard library only: pandas and the
controller registry load when a rollout's table or a controller is first asked for.
"""

from mpc_zoo.model import Obstacle, Problem
from mpc_zoo.references import Circle, Lissajous, Reference, Samples, Waypoints
from mpc_zoo.scenarios import Scenario, ScenarioError, load_scenario
from mpc_zoo.simulate import Rollout, simulate

__all__ = [
    "Circle",
    "Lissajous",
    "Obstacle",
    "Problem",
    "Reference",
    "Rollout",
    "Samples",
    "Scenario",
    "ScenarioError",
    "Waypoints",
    "load_scenario",
    "simulate",
]
__version__ = "0.1.0"
