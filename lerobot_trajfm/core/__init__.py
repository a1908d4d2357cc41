"""The method itself in plain torch: objectives, ODE solvers, encoders, EMA, DDPM baseline.

Nothing in this subpackage imports LeRobot.
"""
