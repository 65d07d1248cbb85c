"""The peers' comparison script names its rows' controllers and settings correctly."""

from __future__ import annotations

import pytest

from mpc_zoo.controllers.sqp import SQPController
from studies.peers.versus import PAIRS, make_labelled


def test_a_label_with_settings_builds_that_controller_with_them() -> None:
    controller = make_labelled("rti-osqp qp_tol=1e-7")
    assert isinstance(controller, SQPController)
    assert controller.qp_tol == pytest.approx(1e-7)
    default = make_labelled("rti-osqp")
    assert isinstance(default, SQPController)
    assert default.qp_tol == pytest.approx(1e-4)


def test_every_row_solves_the_peers_problem_unless_the_label_names_a_preset() -> None:
    # the project's default has rows no peer writes; both sides of a pair take the peers'
    from mpc_zoo.cec import resolve_settings
    from mpc_zoo.controllers.peers.common import PEER_DEFAULT_PRESET

    project = make_labelled("rti-osqp")
    assert project.cec.settings == resolve_settings(PEER_DEFAULT_PRESET)  # type: ignore[attr-defined]
    named = make_labelled("rti-osqp preset=tuned")
    assert named.cec.settings == resolve_settings("tuned")  # type: ignore[attr-defined]


def test_a_label_reads_values_as_the_studies_set_does() -> None:
    controller = make_labelled("nlp-ipopt preset=tuned-risk hard_obstacles=True")
    assert controller.cec.settings.hard_obstacles is True  # type: ignore[attr-defined]


def test_a_bad_setting_in_a_label_is_the_controllers_own_error() -> None:
    with pytest.raises(ValueError, match="qp_tol"):
        make_labelled("rti-osqp qp_tol=-1")


def test_every_pair_names_a_registered_counterpart() -> None:
    import mpc_zoo.controllers as controllers

    names = set(controllers.registered())
    for peer, project, _ in PAIRS:
        assert peer in names
        assert project.split()[0] in names
