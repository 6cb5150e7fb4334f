"""Geometry: what an arm is and where its end goes, with no learning and no search. The arm contract
and its kinds (``arms/``: chains, URDF arms, measured arms; PyBullet as the URDF reference), rotations and
the normalised 9-vector (``kinematics``), metres and quaternions at the boundary (``units``), URDF text
checks. Imports the core and ``kernels`` only."""
