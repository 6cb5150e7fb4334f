"""Help texts shared by every command: the pose layout and two real examples per command.

``EXAMPLES[name]`` is plain text; :func:`epilog` gives the text to pass as a Typer command's
``epilog=`` (the pose layout, then the examples, escaped for Rich markup so that ``[x, y, z]`` shows
as written). Every command's ``--help`` should end with it: ``app.command("solve",
epilog=epilog("solve"))``.
"""

from __future__ import annotations

POSE_LAYOUT = """\
Poses. --pose X,Y,Z[,QX,QY,QZ,QW] and CSV/Parquet target columns x,y,z [qx,qy,qz,qw | roll,pitch,yaw]:
metres for URDF arms (arm lengths for the --chain arms), quaternion in x, y, z, w order (ROS/scipy;
normalised), roll/pitch/yaw in radians (R = Rz(yaw) Ry(pitch) Rx(roll)); 3 numbers = position only.
Inside datasets, models and the 'pose'/'target' columns: the 9-vector [x, y, z / arm length, z axis (3),
x axis (3)] of the end-effector link in the base link's frame; `dcmik info FILE` shows the arm length."""

EXAMPLES: dict[str, str] = {
    "gen-data": """\
Examples:
  dcmik gen-data --chain 5 --samples 20000 --seed 0 --out data.parquet
  dcmik gen-data --urdf franka_panda/panda.urdf --ee-link panda_hand --samples 20000 --out panda.parquet""",
    "train": """\
Examples:
  dcmik train --data data.parquet --out model.pt --epochs 60
  dcmik train --data panda.parquet --out panda.pt --cell lstm --epochs 40 --seed 1""",
    "solve": """\
Examples:
  dcmik solve --urdf franka_panda/panda.urdf --ee-link panda_hand --method exact --pose 0.5,0.1,0.4,1,0,0,0 --out a.csv
  dcmik solve --model model.pt --random 100 --restarts 2 --iterations 300 --out sol.parquet
  (a targets CSV: columns x,y,z,qx,qy,qz,qw in metres; any solution file works as --start)

Which method for which arm (measured by make realarm: reports/realarm):
  matches its URDF: --method exact on the URDF
  geometric error, measurements: dcmik calibrate, then --method exact on
    the calibrated URDF, open loop
  + transmission or compliance: calibrate, train --prior CAL.urdf (a
    residual DCM), --method lm; add --plant for 0.1 mm at fewest queries
  a plant, no measurements: --method exact --plant on the nominal URDF
  no kinematic model: train the DCM on measurements, --method lm --plant

With --plant (reports/realarm/moves.md: a Panda with transmission error,
compliance and 1 mm origin errors, 200 targets at 0.1 mm / 0.001 rad,
default settings): --plant-policy model-first (the default) searches on the
model and moves the arm only to its answers: exact on the calibrated URDF
and lm on the residual DCM 100 % in 2 moves median, 3 at most (2.0 per
target); per-step (the paper's eq. 4, a measurement every step) took 11
median, 389-538 at most. --max-moves caps the moves per target (default
10); --measurements-out FILE.csv keeps every move for the next calibrate.""",
    "eval": """\
Examples:
  dcmik eval --model model.pt --out eval --targets 100 --iterations 300
  dcmik eval --model dcm.pt --model lstm.pt --out eval --methods gradient,lm,exact""",
    "calibrate": """\
Examples:
  dcmik calibrate --urdf franka_panda/panda.urdf --ee-link panda_hand --measurements tracker.csv --out panda-cal.urdf
  dcmik calibrate --urdf ur5.urdf --ee-link tool0 --measurements m.parquet --holdout 0.3 --out ur5-cal.urdf
  (measurements: a column per movable joint, by name, and x,y,z,qx,qy,qz,qw in metres)""",
    "plan-poses": """\
Examples:
  dcmik plan-poses --urdf franka_panda/panda.urdf --ee-link panda_hand --count 100 --seed 0 --out poses.csv
  dcmik plan-poses --urdf ur5.urdf --ee-link tool0 --count 60 --candidates 5000 --out ur5-poses.csv
  (measure the arm at each row, add x,y,z,qx,qy,qz,qw, then: dcmik calibrate --measurements poses.csv)""",
    "export": """\
Examples:
  dcmik export --model panda-dcm.pt --out panda-dcm.safetensors   (then: dcmik solve --model panda-dcm.safetensors)
  dcmik export --model panda-dcm.pt --out panda-dcm.onnx   (inputs q (batch, dof); outputs position, quaternion)""",
    "info": """\
Examples:
  dcmik info model.pt
  dcmik info panda.parquet --urdf-out panda-arm.urdf
  dcmik info franka_panda/panda.urdf --ee-link panda_hand""",
}


def epilog(command: str) -> str:
    """The ``epilog=`` text of ``command``: the pose layout and its examples, escaped for Rich markup."""
    from rich.markup import escape

    return escape(f"{POSE_LAYOUT}\n\n{EXAMPLES[command]}")
