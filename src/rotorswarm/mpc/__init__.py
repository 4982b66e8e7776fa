"""Receding-horizon pieces shared by the MPC controllers and planners (thesis chapters 3–5).

* :mod:`~rotorswarm.mpc.result`: the one solve-result type, the DAQP call every QP goes through, statistics.
* :mod:`~rotorswarm.mpc.condensed`: the condensed linear predictions (states eliminated).
* :mod:`~rotorswarm.mpc.limits`: the MPC's boxes (with the hover offset ū − g e3 defined once) and the
  obstacle-flight limits and weights.
* :mod:`~rotorswarm.mpc.linear`: the per-axis and block QPs of the linear MPC (4.4), batched over vehicles.
* :mod:`~rotorswarm.mpc.obstacles`: boxes and cylinders, their nominal obstacles and the valid-obstacle
  selection (4.27) with the fly-over / fly-around decision.
* :mod:`~rotorswarm.mpc.obstacle_nlp`: the obstacle-avoiding NLP (4.26)–(4.30), IPOPT and SQP/DAQP.
* :mod:`~rotorswarm.mpc.guide`, :mod:`~rotorswarm.mpc.route`, :mod:`~rotorswarm.mpc.follow`: the global A*
  guide, its routes and their following (beyond the thesis).
* :mod:`~rotorswarm.mpc.obstacle_planner`: the obstacle NLP as an online trajectory planner (thesis 1.2, 4.8).

The controllers built on them live in :mod:`rotorswarm.control` (``mpc``, ``obstacle_mpc``, ``planner``).
Nothing here imports them: apart from the planner (a reference, docs/architecture.md's "references" layer,
which takes :mod:`rotorswarm.control.base`'s types), this package is maths.
"""
