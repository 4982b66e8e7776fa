"""The thesis's reported numbers, in one table: what every reproduction is compared with.

Sources (the thesis, and its numbers as collected in ``docs/thesis-notes.md``): Exp. 2 waypoints, Fig. 3.10 and Table 3.2 (RMSE per
controller over 13 trials, mean and range; the planner's peaks, 3.6.3); Exp. 3 the tilted eight, Table 3.3
(V = 1.25 m/s, max tilt 40.3°); Exp. 4 gusts (RobOR+ in front of the fans); Table 4.1 (the square, nominal /
tube / robust MPC); Fig. 4.5 (the three obstacle scenarios, outcomes only); 5.4 (formations: every case
converges; figures only). Qualitative statements are kept as the thesis words them.
"""

from __future__ import annotations

from typing import Any

THESIS: dict[str, dict[str, Any]] = {
    "observer": {"outcome": "(figures only)"},
    "waypoint": {
        "rmse_cm": {"robor+": 5.127, "robor": 13.935, "geotrack": 22.162},
        "rmse_range_cm": {"robor+": [4.730, 5.838], "robor": [8.327, 19.078], "geotrack": [17.453, 28.359]},
        "planner_max_acc_xy": 25.23,
        "planner_max_speed": 3.0,
        "rmse_trend": "RobOR grows, RobOR+ flat",
    },
    "eight": {
        "rmse_cm": {"robor+": 11.905, "robor": 13.559, "geotrack": 22.873},
        "max_tilt_deg": 40.3,
        "speed_m_s": 1.25,
    },
    "gusts": {"rmse_cm": 2.09, "rmse_range_cm": [1.541, 3.039]},
    "mpc-square": {
        "square_rmse_cm": {"nominal": 32.52, "tube": 13.86, "robust": 6.46},
        "vertical_offset": "nominal: up to 30 cm",
    },
    "obstacles": {
        "outcome": {"1": "around the tall boxes, over the short one", "2": "over", "3": "stuck", "3-guided": "— (ours)"}
    },
    "formations": {"outcome": "converged"},
}


def thesis(experiment: str, *keys: str) -> Any:
    """``THESIS[experiment][k1][k2]…``; a missing entry is a KeyError naming the path."""
    v: Any = THESIS[experiment]
    for k in keys:
        v = v[k]
    return v
