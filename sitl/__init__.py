"""Simulated multicopter autopilot: a kinematic vehicle model and an ArduCopter-style MAVLink server."""
