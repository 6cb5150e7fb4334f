"""Calibration: an arm's model fitted to measured poses (``dcmik calibrate``): the URDF's path
parameters and the joints' physical error terms. Imports ``data``, ``geometry`` and below; the learning and
solving layers may use what it fits (a prior, a plant)."""
