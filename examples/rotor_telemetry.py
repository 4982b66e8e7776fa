"""Rotor-speed telemetry against a motor lag the model gets wrong (docs/model.md, "Rotor telemetry").

RobOR+'s observer passes the commanded wrench through the nominal motor model (the airframe's time
constant). When the real motors are slower than the model believes, the difference is taken for an
external wrench and compensated. With ``sensing.rotor_telemetry`` the vehicle reports its rotor speeds at
every control step and the observer's motor model starts each interval from them, so only one interval's
response is predicted. Each case flies a 1 m circle at 1 m/s with realistic sensing, three seeds, the
plant's motor time constant the model's × ``scale``; printed: the median RMSE after 3 s.

Run: ``python examples/rotor_telemetry.py [--seeds 3]``.
"""

import argparse
from dataclasses import replace

import numpy as np

import rotorswarm as rs
from rotorswarm.vehicle.airframe import load_airframe

CASES = (("crazyflie", 1.0), ("crazyflie", 1.6), ("quadroxl", 1.0), ("quadroxl", 3.0))


def rmse_cm(name: str, scale: float, telemetry: bool, seed: int) -> float:
    af = load_airframe(name)
    plant = replace(af, motor=replace(af.motor, time_constant=af.motor.time_constant * scale))
    spec = rs.FlightSpec(
        airframe=af,
        controller="robor+",
        reference=rs.Circle(center=np.array([0.0, 0.0, 1.0]), radius=1.0, speed=1.0, ramp_s=1.0),
        start=np.array([[1.0, 0.0, 1.0]]),
        sensing=rs.SensingSpec(realistic=True, rotor_telemetry=telemetry),
        seed=seed,
        plant_airframes=(plant,),
    )
    res = rs.assemble(spec).run(8.0)
    e = np.linalg.norm(res.log["position"] - res.log["ref_position"], axis=2)[:, 0]
    return 100.0 * float(np.sqrt(np.mean(e[res.log["t"] > 3.0] ** 2)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=3, help="seeds per case (default 3)")
    args = ap.parse_args()
    print(f"{'airframe':10s} {'plant tau':>10s} {'no telemetry':>13s} {'telemetry':>10s}   (RobOR+ RMSE, cm)")
    for name, scale in CASES:
        med = [
            float(np.median([rmse_cm(name, scale, tel, s) for s in range(1, args.seeds + 1)])) for tel in (False, True)
        ]
        print(f"{name:10s} {'x' + format(scale, 'g'):>10s} {med[0]:13.2f} {med[1]:10.2f}")


if __name__ == "__main__":
    main()
