"""The simulated world: geometry, robot, lidar, GPS, wheel odometry, routes, recording.

These modules import nothing of ours outside `sim.world` (and `sim.errors`).
"""
