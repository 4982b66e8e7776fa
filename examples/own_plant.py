"""Fly a rotorswarm controller on a plant of your own (docs/api.md, "Bringing your own plant").

The plant is a rigid body with a unit quaternion (w, x, y, z) integrated by scipy's ``solve_ivp``; it
stands for any outside simulator. rotorswarm sees it only through ``Airframe.from_rotors`` (rotor
positions, spins and coefficients), ``StateEstimate.from_state`` and ``Reference.from_flat_outputs``, and
is told the wrench the rotors produced (``applied=``) at every step, which RobOR+'s observer needs (without
it the next step raises ``ControllerError``). The flight: a 1 m circle at 1.5 m/s from rest, with a push of
0.9 N the controller is not told of.

Run: ``python examples/own_plant.py`` (prints the circle's RMSE and the push RobOR+ estimated).
"""

import numpy as np
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation

import rotorswarm as rs

m, J, P = 1.5, np.diag([0.03, 0.03, 0.05]), 0.177 * np.array([[1, 1, 0], [-1, -1, 0], [1, -1, 0], [-1, 1, 0]])
af = rs.Airframe.from_rotors("x-quad", m, J, P, spins=[1, 1, -1, -1], c_T=1.9e-5, c_Q=2.7e-7)  # X, 25 cm arms
ctrl, alloc = rs.make_controller("robor+", rs.VehicleModel.of(af)), rs.Allocator(af)
push = np.array([0.8, -0.4, 0.0])  # N, world frame: unknown to the controller


def plant(t, x, thrust, torque):  # x = (position, velocity, quaternion wxyz, body rates), z up
    qw, qv, w = x[6], x[7:10], x[10:13]
    acc = Rotation.from_quat(np.roll(x[6:10], -1)).apply([0, 0, thrust]) / m - [0, 0, 9.81] + push / m
    dq = 0.5 * np.concatenate([[-qv @ w], qw * w + np.cross(qv, w)])  # q̇ = ½ q ⊗ (0, ω)
    return np.concatenate([x[3:6], acc, dq, np.linalg.solve(J, torque - np.cross(w, J @ w))])


def circle(t, w=1.5):  # the flat outputs of a 1 m circle at 1.5 m/s: position, velocity, acceleration, jerk
    c, s = np.cos(w * t), np.sin(w * t)
    return rs.Reference.from_flat_outputs([c, s, 1.5], w * np.array([-s, c, 0]), -(w**2) * np.array([c, s, 0]),
                                          w**3 * np.array([s, -c, 0]))  # fmt: skip


x, wrench, errors = np.array([1, 0, 1.5, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0.0]), None, []
for k in range(700):  # 7 s at 100 Hz
    t = k * 0.01
    est = rs.StateEstimate.from_state(x[:3], x[3:6], x[6:10], x[10:], quaternion_order="wxyz")
    ref = circle(t)
    cmd = ctrl.safe_update(t, est, ref, applied=wrench)  # the wrench applied since the last step
    wrench = alloc.speeds_to_wrench(alloc(cmd.thrust, cmd.torque))  # what the rotor speeds sent produce
    x = solve_ivp(plant, (t, t + 0.01), x, args=(wrench[0, 0], wrench[0, 1:])).y[:, -1]
    x[6:10] /= np.linalg.norm(x[6:10])
    errors += [np.linalg.norm(est.position - ref.position)] if t > 3.0 else []
print(f"circle RMSE {np.sqrt(np.mean(np.square(errors))):.3f} m, push estimate {ctrl.telemetry['force_estimate'][0]} N")
