"""The study figures: one style per controller, files written, units on every axis, the
baseline clipped to the map, the CEC cluster zoomed, the GIF legend off the map."""

from __future__ import annotations

import itertools
import re
from collections.abc import Iterator
from pathlib import Path

import matplotlib.colors as mcolors
import numpy as np
import pandas as pd
import pytest
from matplotlib.figure import Figure
from PIL import Image

import mpc_zoo.controllers as controllers
from mpc_zoo.controllers.family import NAME_PALETTE
from mpc_zoo.model import Problem, reference, signed_distance
from studies import plots
from studies.plots import compute, errors, paths, style

FAMILY_MEMBERS = ["baseline-p", "nlp-ipopt", "nlp-fatrop", "rti-osqp", "sqp-osqp", "gpi"]
"""Three families of one and two of two (controllers need not be installed: the tables are
made up)."""
N_STEPS = 60
SEEDS = (0, 1, 2)


def _lab(hex_color: str) -> np.ndarray:
    """CIELAB (D65) of an sRGB colour."""
    rgb = np.asarray(mcolors.to_rgb(hex_color))
    linear = np.where(rgb <= 0.04045, rgb / 12.92, ((rgb + 0.055) / 1.055) ** 2.4)
    to_xyz = np.array(
        [[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]]
    )
    xyz = to_xyz @ linear / np.array([0.95047, 1.0, 1.08883])
    f = np.where(xyz > 0.008856, np.cbrt(xyz), 7.787 * xyz + 16 / 116)
    return np.array([116 * f[1] - 16, 500 * (f[0] - f[1]), 200 * (f[1] - f[2])])


def _delta_e94(first: str, second: str) -> float:
    """CIE94 colour difference (graphic arts), symmetrised."""

    def one_way(a: np.ndarray, b: np.ndarray) -> float:
        c1, c2 = np.hypot(a[1], a[2]), np.hypot(b[1], b[2])
        dh2 = max((a[1] - b[1]) ** 2 + (a[2] - b[2]) ** 2 - (c1 - c2) ** 2, 0.0)
        return float(
            np.sqrt(
                (a[0] - b[0]) ** 2
                + ((c1 - c2) / (1 + 0.045 * c1)) ** 2
                + dh2 / (1 + 0.015 * c1) ** 2
            )
        )

    a, b = _lab(first), _lab(second)
    return min(one_way(a, b), one_way(b, a))


# -- styles --------------------------------------------------------------------------------
def test_every_registered_controller_has_its_own_colour_and_marker() -> None:
    names = controllers.registered(include_benchmark=True)
    styles = {name: plots.controller_style(name) for name in names}
    assert len({s.color for s in styles.values()}) == len(names)
    assert len({(s.marker, s.filled) for s in styles.values()}) == len(names)
    for (a, sa), (b, sb) in itertools.combinations(styles.items(), 2):
        assert _delta_e94(sa.color, sb.color) >= 12.0, (a, b)


def test_a_family_shares_a_line_style_and_families_differ() -> None:
    styles = list(plots.FAMILY_LINESTYLES.values())
    assert len({repr(s) for s in styles}) == len(styles)
    for name in controllers.registered(include_benchmark=True):
        family = plots.family_of(name)
        if family in plots.FAMILY_LINESTYLES:  # a family made up by a test draws solid
            assert plots.controller_style(name).linestyle == plots.FAMILY_LINESTYLES[family]


def test_styles_do_not_move_when_a_controller_is_registered() -> None:
    before = {n: plots.controller_style(n) for n in controllers.registered(include_benchmark=True)}
    spec = controllers.ControllerSpec(
        name="test-plot-newcomer",
        factory="mpc_zoo.controllers.baseline:ProportionalController",
        description="a late registration",
        family="test",
    )
    controllers.register(spec, overwrite=True)
    try:
        after = {n: plots.controller_style(n) for n in before}
        assert after == before
        newcomer = plots.controller_style("test-plot-newcomer")
        assert newcomer.color not in {s.color for s in before.values()}
    finally:
        controllers.unregister("test-plot-newcomer")


def test_the_name_palette_keeps_away_from_every_built_in_colour() -> None:
    names = controllers.registered(include_benchmark=True)
    built_in = {plots.controller_style(n).color for n in names}
    for colour in NAME_PALETTE:
        assert all(_delta_e94(colour, other) >= 12.0 for other in built_in), colour


def test_a_controller_registered_first_moves_no_other_style() -> None:
    """Looks are keyed by name: an entry placed anywhere (here at the front of the
    registry) changes no existing controller's colour or marker."""
    names = controllers.registered(include_benchmark=True)
    before = {n: plots.controller_style(n) for n in names}
    held = dict(controllers.registry._REGISTRY)
    newcomer = controllers.ControllerSpec(
        name="test-plot-first",
        factory="mpc_zoo.controllers.baseline:ProportionalController",
        description="registered ahead of every built-in one",
        family="sqp",
    )
    controllers.registry._REGISTRY.clear()
    controllers.registry._REGISTRY.update({newcomer.name: newcomer, **held})
    try:
        assert controllers.registered(include_benchmark=True)[0] == "test-plot-first"
        assert {n: plots.controller_style(n) for n in names} == before
    finally:
        controllers.registry._REGISTRY.clear()
        controllers.registry._REGISTRY.update(held)


def test_unregistered_names_get_a_style_from_the_name_alone() -> None:
    first = plots.controller_style("from-another-toolkit")
    assert plots.controller_style("from-another-toolkit") == first
    assert first.color in NAME_PALETTE


def test_setting_labels_carry_units() -> None:
    assert plots.setting_label("horizon") == "horizon [steps]"
    assert plots.setting_label("margin") == "margin [m]"
    assert plots.setting_label("q") == "q [-]"


# -- a made-up study -----------------------------------------------------------------------
def _steps_table(problem: Problem) -> pd.DataFrame:
    """Robots following the reference with controller-specific offsets and seed noise; the
    baseline drifts off the map and through an obstacle."""
    rows = []
    t = np.arange(N_STEPS)
    refs = reference(problem, np.arange(N_STEPS + 1))
    for index, name in enumerate(FAMILY_MEMBERS):
        for seed in SEEDS:
            rng = np.random.default_rng(seed)  # common noise, as in a crn study
            noise = rng.normal(0.0, 0.04, (N_STEPS + 1, 2))
            offset = 0.01 * index
            positions = refs[:, :2] + noise + offset
            if name == "baseline-p":
                positions[:, 0] += np.linspace(0.0, 8.0, N_STEPS + 1)  # leaves the map
                positions[N_STEPS // 2] = problem.obstacles[0].center  # inside an obstacle
            error = np.linalg.norm(positions[1:] - refs[1:, :2], axis=1)
            rows.append(
                pd.DataFrame(
                    {
                        "controller": name,
                        "seed": seed,
                        "t": t,
                        "x": positions[:-1, 0],
                        "y": positions[:-1, 1],
                        "theta": refs[:-1, 2],
                        "next_x": positions[1:, 0],
                        "next_y": positions[1:, 1],
                        "next_theta": refs[1:, 2],
                        "pos_error": error,
                        "clearance": signed_distance(problem, positions[1:]),
                        "step_time": 1e-3 * (index + 1) * (1.0 + 0.1 * rng.random(N_STEPS)),
                        "solve_time": 0.0 if name == "baseline-p" else 5e-4 * (index + 1),
                    }
                )
            )
    return pd.concat(rows, ignore_index=True)


@pytest.fixture
def problem() -> Problem:
    return Problem()


@pytest.fixture
def steps(problem: Problem) -> pd.DataFrame:
    return _steps_table(problem)


@pytest.fixture
def figures(monkeypatch: pytest.MonkeyPatch) -> Iterator[dict[str, Figure]]:
    """Every figure the plot functions save, by stem (they are closed once saved)."""
    saved: dict[str, Figure] = {}

    def recording_save(fig: Figure, out_dir: Path, stem: str, *args: object) -> list[Path]:
        saved[stem] = fig
        return style.save(fig, out_dir, stem, *args)  # type: ignore[arg-type]

    for module in (paths, errors, compute):
        monkeypatch.setattr(module, "save", recording_save)
    yield saved


def _error_tables(steps: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The runs and summary tables the error-vs-time figure reads: the CEC four at about
    22, GPI at 31 and the baseline at 290 (the shootout's shape)."""
    errors_by_name = {
        "baseline-p": 290.0,
        "nlp-ipopt": 21.9,
        "nlp-fatrop": 22.1,
        "rti-osqp": 22.6,
        "sqp-osqp": 21.9,
        "gpi": 31.0,
    }
    runs = pd.DataFrame(
        [
            {
                "controller": name,
                "seed": seed,
                "status": "ok",
                "step_time_median": steps.loc[steps["controller"] == name, "step_time"].median(),
            }
            for name in errors_by_name
            for seed in SEEDS
        ]
    )
    summary = pd.DataFrame(
        {
            "aligned_error_trans_mean": errors_by_name,
            "aligned_error_trans_std": dict.fromkeys(errors_by_name, 0.7),
        }
    )
    return runs, summary


def test_every_figure_is_written_with_units_on_every_labelled_axis(
    tmp_path: Path, steps: pd.DataFrame, problem: Problem, figures: dict[str, Figure]
) -> None:
    runs, summary = _error_tables(steps)
    written = [
        *plots.plot_trajectories(steps, problem, tmp_path, full_grid=True),
        *plots.plot_position_error(steps, problem, tmp_path),
        *plots.plot_time_distributions(steps, tmp_path),
        *plots.plot_error_vs_time(runs, summary, tmp_path, floor=12.0),
    ]
    stems = {"trajectories", "trajectories_grid", "position_error", "step_times", "error_vs_time"}
    assert {p.name for p in written} == {f"{s}.{f}" for s in stems for f in plots.FORMATS}
    assert all(p.stat().st_size > 1000 for p in written)
    assert set(figures) == stems
    unit = re.compile(r"\[[^\]]+\]")
    for stem, fig in figures.items():
        labelled = 0
        for ax in fig.axes:
            if not ax.get_visible():
                continue
            for label in (ax.get_xlabel(), ax.get_ylabel()):
                if label:
                    labelled += 1
                    assert unit.search(label), (stem, label)
        assert labelled >= 2, stem


def test_trajectories_show_one_controller_per_family_clipped_to_the_map(
    tmp_path: Path, steps: pd.DataFrame, problem: Problem, figures: dict[str, Figure]
) -> None:
    plots.plot_trajectories(steps, problem, tmp_path)
    (ax,) = figures["trajectories"].axes
    lines = {str(line.get_label()): line for line in ax.get_lines()}
    robots = {label: line for label, line in lines.items() if ": " in label}
    shown = {label.split(": ", 1)[1].split(" (")[0] for label in robots}
    assert shown == {"baseline-p", "nlp-ipopt", "rti-osqp", "gpi"}  # first of each family
    for label, line in robots.items():
        name = label.split(": ", 1)[1].split(" (")[0]
        assert line.get_color() == plots.controller_style(name).color
        # clipped to the map frame (a rectangle clips through the clip box)
        box = line.get_clip_box()
        assert box is not None, name
        clip = box.transformed(ax.transData.inverted())
        np.testing.assert_allclose(clip.get_points(), [problem.map_min, problem.map_max])
    baseline = next(label for label in robots if "baseline-p" in label)
    assert "off the map" in baseline and "collision step" in baseline
    x, _ = robots[baseline].get_data()
    assert np.max(x) > problem.map_max[0]  # the data leave the map; the clip hides that
    legend_artist = ax.get_legend()
    assert legend_artist is not None
    legend = [t.get_text() for t in legend_artist.get_texts()]
    assert "leaves the map" in legend


def test_position_error_shows_each_members_difference_to_its_family_reference(
    tmp_path: Path, steps: pd.DataFrame, problem: Problem, figures: dict[str, Figure]
) -> None:
    plots.plot_position_error(steps, problem, tmp_path)
    fig = figures["position_error"]
    difference_axes = [ax for ax in fig.axes if ax.get_ylabel().startswith("minus nlp-ipopt")]
    assert len(difference_axes) == 1
    (curve,) = [
        line
        for line in difference_axes[0].get_lines()
        if str(line.get_label()).startswith("nlp-fat")
    ]
    by_seed = steps.pivot_table(index="t", columns=["controller", "seed"], values="pos_error")
    expected = (by_seed["nlp-fatrop"] - by_seed["nlp-ipopt"]).mean(axis=1).to_numpy()
    np.testing.assert_allclose(np.asarray(curve.get_ydata(), dtype=float), expected, atol=1e-12)
    mean_abs = np.abs((by_seed["nlp-fatrop"] - by_seed["nlp-ipopt"]).to_numpy()).mean()
    assert f"mean |diff| {mean_abs:.2g} m" in str(curve.get_label())


def test_error_vs_time_zooms_on_the_cec_cluster(
    tmp_path: Path, steps: pd.DataFrame, figures: dict[str, Figure]
) -> None:
    runs, summary = _error_tables(steps)
    plots.plot_error_vs_time(runs, summary, tmp_path, floor=12.0)
    overview, zoom = figures["error_vs_time"].axes
    low, high = zoom.get_ylim()
    assert low < 21.9 and high > 22.6 and high < 31.0  # the CEC four, not GPI
    assert zoom.get_yscale() == "linear" and overview.get_yscale() == "log"
    named = {text.get_text() for text in zoom.texts}
    assert named == {"nlp-ipopt", "nlp-fatrop", "rti-osqp", "sqp-osqp"}


def test_no_zoom_when_there_is_no_cluster(
    tmp_path: Path, steps: pd.DataFrame, figures: dict[str, Figure]
) -> None:
    runs, summary = _error_tables(steps)
    keep = ["baseline-p", "gpi"]
    plots.plot_error_vs_time(runs, summary.loc[keep], tmp_path)
    assert len(figures["error_vs_time"].axes) == 1


def test_gif_legend_lies_below_the_map(
    tmp_path: Path, steps: pd.DataFrame, problem: Problem
) -> None:
    fig, _ = plots.rollout_animation(steps, problem, "nlp-ipopt", 0, stride=10)
    fig.canvas.draw()
    (ax,) = fig.axes
    (legend,) = fig.legends
    map_box = ax.get_window_extent()
    legend_box = legend.get_window_extent()
    assert legend_box.y1 <= map_box.y0  # display y grows upwards: wholly below
    assert "[m]" in ax.get_xlabel() and "[m]" in ax.get_ylabel()
    gif = plots.animate_rollout(steps, problem, tmp_path / "run.gif", "nlp-ipopt", 0, stride=10)
    with Image.open(gif) as image:
        assert getattr(image, "n_frames", 1) == len(range(0, N_STEPS + 1, 10))
