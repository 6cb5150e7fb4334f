"""Learning: the forward models and their training: the pose model and its cells (``model``,
``recurrent/``), a learned residual over a kinematic prior, checkpoints, schedules, the epoch loop and its
several-process form. Imports ``calibration``, ``data``, ``geometry``, ``kernels`` and the core."""
