"""Figures of a study, drawn from its tables alone (matplotlib, Agg backend).

Each figure is written as PNG (for the Markdown report) and PDF (for papers). Geometry is
drawn to scale: equal aspect, obstacles as circles, the map boundary as a frame.

Every controller has one style (colour, marker, line style) in every figure of every
study: :func:`controller_style` derives it from the controller's place in the registry and
its family, never from its position in one figure's list.

- :mod:`studies.plots.style`: the styles, rc settings, map scene and saving;
- :mod:`studies.plots.paths`: trajectories (overview and grid) and the GIF;
- :mod:`studies.plots.errors`: position error over time, per family;
- :mod:`studies.plots.compute`: time distributions and error against step time;
- :mod:`studies.plots.breakdown`: where a step's time goes (solver, fill, rest).
"""

from studies.plots.breakdown import PART_LABELS, plot_time_breakdown
from studies.plots.compute import CLUSTER_RATIO, plot_error_vs_time, plot_time_distributions
from studies.plots.errors import plot_position_error
from studies.plots.paths import (
    animate_rollout,
    family_representatives,
    plot_trajectories,
    plot_trajectory_grid,
    rollout_animation,
)
from studies.plots.style import (
    FAMILY_LINESTYLES,
    FORMATS,
    MARKER_SHAPES,
    SETTING_UNITS,
    STYLE,
    TIME_FLOOR_S,
    SeriesStyle,
    controller_style,
    draw_scene,
    family_of,
    save,
    setting_label,
)

__all__ = [
    "CLUSTER_RATIO",
    "FAMILY_LINESTYLES",
    "FORMATS",
    "MARKER_SHAPES",
    "PART_LABELS",
    "SETTING_UNITS",
    "STYLE",
    "TIME_FLOOR_S",
    "SeriesStyle",
    "animate_rollout",
    "controller_style",
    "draw_scene",
    "family_of",
    "family_representatives",
    "plot_error_vs_time",
    "plot_position_error",
    "plot_time_breakdown",
    "plot_time_distributions",
    "plot_trajectories",
    "plot_trajectory_grid",
    "rollout_animation",
    "save",
    "setting_label",
]
