"""Importing this module registers every provisional row
(:mod:`mpc_zoo.controllers.provisional`): the plugin a study takes to run them,
``--plugin mpc_zoo.controllers.provisional_rows``; the study's workers import it too."""

from __future__ import annotations

from mpc_zoo.controllers.provisional import register_provisional

REGISTERED: tuple[str, ...] = tuple(register_provisional())
"""The rows this import registered."""
