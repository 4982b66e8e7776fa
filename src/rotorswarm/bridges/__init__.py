"""The edges to flight controllers and ground stations (docs/bridges.md).

``frames`` (ENU/FLU ↔ NED/FRD, quaternion orders, thrust normalisation), ``betaflight`` / ``msp`` /
``firmware`` / ``sitl_flight`` (Betaflight 4.6 SITL in the loop), ``mavlink`` (vehicles as MAVLink
systems, the world's telemetry hook, the offboard link). Nothing is imported here: ``import rotorswarm``
stays free of pymavlink.
"""
