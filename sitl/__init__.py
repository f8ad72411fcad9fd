"""The tacflight simulator: worlds, depth camera, quadrotor, PX4-like MAVLink autopilot.

``sitl`` may import ``tacflight``; ``tacflight`` never imports ``sitl``.
"""
