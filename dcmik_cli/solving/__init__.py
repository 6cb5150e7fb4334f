"""Solving: inverse kinematics on a model: the solver registry and the loop (``solvers/``), the
plants that stand for a real arm (``plants/``), starts, tool frames and solution files. Imports every
layer below (learning, calibration, data, geometry, kernels, the core), none above."""
