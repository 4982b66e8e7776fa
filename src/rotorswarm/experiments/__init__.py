"""The thesis's experiments, reproduced (``rotorswarm reproduce NAME``): one module per experiment.

=================  =====================================================================================
``observer``       Exp. 1 (3.6.2): the wrench observer against known weights            :mod:`.observer`
``waypoint``       Exp. 2 (3.6.3): waypoints, RMSE per controller over a battery        :mod:`.waypoint`
``eight``          Exp. 3 (3.6.4): the tilted eight                                     :mod:`.eight`
``gusts``          Exp. 4 (3.6.5): RobOR+ in gusts                                      :mod:`.gusts`
``mpc-square``     Table 4.1: nominal, tube and robust MPC on the square                :mod:`.mpc_square`
``obstacles``      Fig. 4.5: the obstacle scenarios                                     :mod:`.obstacles`
``formations``     5.4: the formation cases with the vehicle simulation                 :mod:`.formations`
``chapter3``       the four chapter-3 experiments and a summary beside the thesis's numbers
=================  =====================================================================================

Each module registers an :class:`~rotorswarm.experiments.registry.Experiment` (its trials, evaluation,
figures and summary rows); the thesis's numbers are in :mod:`rotorswarm.experiments.thesis`; the trials are
built by :mod:`rotorswarm.experiments.flights` through the same assembly path as ``rotorswarm fly``.
"""

from __future__ import annotations

from rotorswarm.experiments import eight, formations, gusts, mpc_square, observer, obstacles, waypoint
from rotorswarm.experiments.registry import (
    EXPERIMENTS,
    Experiment,
    groups,
    members,
    names,
    ordered,
    register_experiment,
    reproduce,
    summary_markdown,
    summary_rows,
)

__all__ = [
    "EXPERIMENTS",
    "Experiment",
    "eight",
    "formations",
    "groups",
    "gusts",
    "members",
    "mpc_square",
    "names",
    "observer",
    "obstacles",
    "ordered",
    "register_experiment",
    "reproduce",
    "summary_markdown",
    "summary_rows",
    "waypoint",
]
