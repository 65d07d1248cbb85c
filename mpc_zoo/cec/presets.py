"""The named CEC presets (docs/presets.md) and :func:`resolve_settings`.

Each preset is named by what it adds to the one before it: ``seed`` is the course's
values; ``sigma-margin`` the tuned weights with a fixed multiple of the noise as margin;
``risk-margin`` the margin from a per-stage collision risk; ``risk-hard`` that with the
obstacles themselves hard; ``risk-hard-gradient`` that with the heading room linearised
in the QPs' rows; ``tuned``, the default of every family, that with x_1's rows at the
ray's entry point. The names committed results and records use (``tuned-sigma``,
``tuned-risk``, ``tuned-safe``, ``tuned-gradient``) resolve to the same settings through
:data:`mpc_zoo.presets.PRESET_ALIASES`.
"""

from __future__ import annotations

from typing import Any

from mpc_zoo.cec.settings import CECSettings
from mpc_zoo.presets import COST_WEIGHTS, accepted_names, resolve_preset
from mpc_zoo.presets import DEFAULT_PRESET as SHARED_DEFAULT_PRESET

PRESETS: dict[str, CECSettings] = {
    # The course values: Q = R = I, q = 1, gamma = 0.95, T = 15, no terminal cost.
    "seed": CECSettings(**COST_WEIGHTS["seed"].all_fields()),
    # The tuned weights (docs/presets.md) with a margin that covers two steps of noise: the
    # robot cannot back away (v >= 0), so a push toward an obstacle can be followed by a
    # second one before it has turned. Chosen on held-out seeds 100-139 in both noise modes
    # (nlp-fatrop: aligned 22.26 crn / 22.11 course, no collision; the one-step margin gave
    # 21.96 but 2 collision steps in course mode). Its rows are plain tangents, which every
    # peer toolkit writes, so it is the peers' preset; over 2000 fresh episodes it collides
    # in 2-9 of them (docs/safety.md).
    "sigma-margin": CECSettings(**COST_WEIGHTS["tuned"].all_fields(), margin_growth_steps=2),
    # The tuned weights with the margin from a risk level (mpc_zoo.risk; docs/safety.md):
    # per-stage risk 3.2e-5 (4.0 sigma) of the noise accumulated over two steps, plus
    # heading room, and (for the linearising controllers) x_1's exact half-space. Chosen
    # with nlp-fatrop and rti-osqp on held-out seeds 1000-1199 in both noise modes against
    # a larger uniform margin and other risk levels.
    "risk-margin": CECSettings(
        **COST_WEIGHTS["tuned"].all_fields(),
        margin_growth_steps=2,
        margin_rule="risk",
        collision_risk=3.2e-5,
        heading_room=True,
        exact_first_stage=True,
    ),
}
# risk-margin with the obstacles themselves hard: nlp-ipopt and nlp-fatrop have no collision
# in 2000 fresh episodes per noise mode with it (docs/safety.md, its *-hard-2000 runs), at
# about 2 % more aligned error than sigma-margin; the linearising controllers pay about
# 4.5 %, because they hold the heading room at the nominal heading.
PRESETS["risk-hard"] = PRESETS["risk-margin"].replace(hard_obstacles=True)
# risk-hard with the heading room linearised in the QPs' obstacle rows (and the base margin
# kept as a second row), which brings the linearising controllers' price down from about
# 4.5 % to 2.5-3.0 % (held-out seeds 1000-1199, both noise modes); the NLP solves the exact
# margin, so for it this is risk-hard. docs/safety.md's 2000- and 1000-episode studies of
# the linearising controllers run it.
PRESETS["risk-hard-gradient"] = PRESETS["risk-hard"].replace(heading_room_gradient=True)
# The default: risk-hard-gradient with x_1's rows taken where the measured heading's ray
# enters an obstacle, for a robot inside that obstacle's margin (first_stage_entry). A
# tangent at a nominal x_1 beyond the entry tells the QPs that driving on reduces the
# violation, and they drive x_1 onto the obstacle's edge: one of ltv-osqp's two collision
# episodes in 2000 crn episodes under risk-hard-gradient (seed 11023, with rti-clarabel and
# ltv-clarabel), and the one of sqp-osqp and sqp-clarabel in 1000 (seed 10960). The NLP's
# rows are exact, so for it "tuned" is risk-hard-gradient and risk-hard (docs/safety.md).
# It keeps the name "tuned", every family's default (mpc_zoo.presets.DEFAULT_PRESET), so
# that a study's --preset tuned means each family's default alike.
PRESETS["tuned"] = PRESETS["risk-hard-gradient"].replace(first_stage_entry=True)

PRESET_NAMES: tuple[str, ...] = accepted_names(PRESETS)
"""Every name a CEC preset answers to: the canonical ones, then their aliases (what the
CEC controllers list in ``preset_names``, so a study's ``--preset`` takes either)."""

DEFAULT_PRESET = SHARED_DEFAULT_PRESET
"""The CEC default, every family's: ``"tuned"``."""


def resolve_settings(preset: str | CECSettings | None = None, **overrides: Any) -> CECSettings:
    """A :class:`CECSettings` from a preset name (canonical or an alias of one, see
    :data:`mpc_zoo.presets.PRESET_ALIASES`) or instance, and field overrides."""
    if preset is None:
        preset = DEFAULT_PRESET
    return resolve_preset(CECSettings, PRESETS, preset, overrides, "CEC")
