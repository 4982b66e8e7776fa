"""The result of one receding-horizon solve, shared by the linear MPCs (4.4), the jerk planner (3.60)
and the obstacle NLP (4.26).

Every solve returns a :class:`SolveResult`, feasible or not: a failed solve has ``ok = False``, a status
saying why and a finite (zero) plan, and its caller falls back on its last feasible plan and counts it.
Every QP here goes through :func:`solve_qp` (DAQP).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import daqp
import numpy as np

DAQP_OK = (1, 2)  # DAQP's exit flags for an optimal (or soft-optimal) solution
DAQP_STATUS = {
    1: "optimal",
    2: "soft-optimal",
    -1: "infeasible",
    -2: "cycling",
    -3: "unbounded",
    -4: "iteration-limit",
    -5: "nonconvex",
    -6: "overdetermined",
}


@dataclass(frozen=True)
class SolveResult:
    """One solve of an MPC's optimisation problem.

    Attributes
    ----------
    plan : numpy.ndarray
        The optimal inputs: ``(N, 3)`` net accelerations (linear MPC, obstacle NLP) or ``(N,)`` jerks of one
        planner axis. Always finite; zeros (or the solver's last finite iterate) when ``ok`` is False, and
        then not to be applied.
    ok : bool
        Whether ``plan`` is a feasible optimum.
    status : str
        ``"optimal"``, ``"unconstrained"`` (the unconstrained optimum satisfied every constraint), a DAQP
        status such as ``"infeasible"``, ``"ipopt: <return status>"``, ``"empty-box"`` or ``"nonfinite"``.
    seconds : float
        Wall time of the solve.
    iterations : int
        Solver iterations (QP sub-problems for the SQP, IPOPT iterations; 0 when not applicable).
    cost : float
        The optimal cost where the solver reports it (for the QPs, without the constant term), else NaN.
    slack : float
        The obstacle NLP's slack ε of the keep-out constraints (0 for the linear problems).
    """

    plan: np.ndarray
    ok: bool
    status: str
    seconds: float = 0.0
    iterations: int = 0
    cost: float = float("nan")
    slack: float = 0.0

    @staticmethod
    def failed(shape: tuple[int, ...], status: str, seconds: float = 0.0, iterations: int = 0) -> SolveResult:
        """A failed solve with a zero plan of ``shape``."""
        return SolveResult(np.zeros(shape), False, status, seconds, iterations)


def solve_qp(
    H: np.ndarray, f: np.ndarray, A: np.ndarray, bu: np.ndarray, bl: np.ndarray, shape: tuple[int, ...]
) -> SolveResult:
    """``min ½ xᵀHx + fᵀx`` s.t. ``bl ≤ x ≤ bu`` on the first variables, then ``bl ≤ A x ≤ bu`` (DAQP's
    layout), with the solution reshaped to ``shape``; an infeasible or non-finite solution is a failure.
    ``H`` and ``A`` must be C-contiguous (they are built once per problem)."""
    t0 = time.perf_counter()
    x, cost, flag, info = daqp.solve(H, np.ascontiguousarray(f), A, np.ascontiguousarray(bu), np.ascontiguousarray(bl))
    seconds = time.perf_counter() - t0
    iterations = int(info["iterations"])
    if flag not in DAQP_OK:
        return SolveResult.failed(shape, DAQP_STATUS.get(flag, f"daqp-{flag}"), seconds, iterations)
    x = np.asarray(x)
    if not np.isfinite(x).all():
        return SolveResult.failed(shape, "nonfinite", seconds, iterations)
    return SolveResult(x.reshape(shape), True, DAQP_STATUS[flag], seconds, iterations, float(cost))


def solve_stats(
    solves: int, failures: int, seconds: Sequence[float], unit: str = "ms", percentiles: Sequence[int] = (50, 99)
) -> dict[str, float | int]:
    """``solves``, ``failed_solves`` and the solve-time percentiles ``solve_<unit>_p<q>`` (NaN without solves)."""
    scale = {"ms": 1e3, "us": 1e6}[unit]
    st = np.array(seconds) * scale
    out: dict[str, float | int] = {"solves": solves, "failed_solves": failures}
    for q in percentiles:
        out[f"solve_{unit}_p{q}"] = float(np.percentile(st, q)) if st.size else float("nan")
    return out
