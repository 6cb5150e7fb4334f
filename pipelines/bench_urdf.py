"""A URDF of dcmik's universal-joint chain (docs/design.md §1.1), so that URDF-only IK libraries can solve
the same arm, and the check that its kinematics match dcmik's analytic chain.

Universal joint ``j`` is ``Rz(a) · Ry(b) · Rx(c)`` followed by the segment ``Trans(0, 0, 1/n)``. In
URDF terms it is three revolute joints about z, y and x with zero-length links between them; the
segment of joint ``j`` becomes the ``origin`` of the next joint (of the fixed joint to the end-effector
link ``ee`` after the last one), so every movable joint turns about the point where the previous
segment ends, exactly as in the analytic chain. Limits are the chain's (``a ∈ [-π/4, π/4]``,
``b, c ∈ [-π/2, π/2]``), and the movable joints appear in dcmik's ``q`` order.

    python -m pipelines.bench_urdf --joints 40 --out out/bench/chain40.urdf   # writes and verifies
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from dcmik_cli.geometry.arms import Arm, chain_arm, urdf_arm_from_text
from dcmik_cli.io import atomic_path

AXES = (("a", "0 0 1"), ("b", "0 1 0"), ("c", "1 0 0"))
EE_LINK = "ee"
BASE_LINK = "base"
FK_TOLERANCE = 1e-6  # docs/design.md §1.2: kinematics agree to 1e-6 (pytorch_kinematics parses origins in float32)


def chain_urdf(joints: int) -> str:
    """URDF text of the ``joints``-joint universal chain; movable joint names match ``chain_arm``'s."""
    arm = chain_arm(joints)
    seg = 1.0 / joints
    inertial = (
        '<inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="0.1"/>'
        '<inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/></inertial>'
    )
    lines = [
        f'<?xml version="1.0"?>\n<robot name="chain{joints}">',
        f'  <link name="{BASE_LINK}">{inertial}</link>',
    ]
    parent = BASE_LINK
    k = 0
    for j in range(joints):
        for axis_name, axis in AXES:
            name = f"j{j}_{axis_name}"
            assert name == arm.joint_names[k]
            lo, hi = arm.lower[k], arm.upper[k]
            z = seg if (j > 0 and axis_name == "a") else 0.0
            child = f"l{j}_{axis_name}"
            lines.append(f'  <link name="{child}">{inertial}</link>')
            lines.append(
                f'  <joint name="{name}" type="revolute"><parent link="{parent}"/><child link="{child}"/>'
                f'<origin xyz="0 0 {z!r}" rpy="0 0 0"/><axis xyz="{axis}"/>'
                f'<limit lower="{lo!r}" upper="{hi!r}" effort="10" velocity="1"/></joint>'
            )
            parent = child
            k += 1
    lines.append(f'  <link name="{EE_LINK}">{inertial}</link>')
    lines.append(
        f'  <joint name="ee_fixed" type="fixed"><parent link="{parent}"/><child link="{EE_LINK}"/>'
        f'<origin xyz="0 0 {seg!r}" rpy="0 0 0"/></joint>'
    )
    lines.append("</robot>\n")
    return "\n".join(lines)


def build_pk_chain(urdf_text: str, ee_link: str, dtype: torch.dtype = torch.float64) -> object:
    """A pytorch_kinematics serial chain; its deep copies recurse once per frame, so long chains need
    a higher recursion limit than Python's default 1000."""
    import pytorch_kinematics as pk

    old = sys.getrecursionlimit()
    sys.setrecursionlimit(max(old, 20_000))
    try:
        return pk.build_serial_chain_from_urdf(urdf_text.encode(), ee_link).to(dtype=dtype)
    finally:
        sys.setrecursionlimit(old)


def pk_poses(chain: object, arm: Arm, q: torch.Tensor) -> torch.Tensor:
    """docs/design.md §1.3 poses ``(N, 9)`` of ``q`` from a pytorch_kinematics serial chain rooted at the base."""
    m = chain.forward_kinematics(q.to(chain.dtype)).get_matrix().to(torch.float64)  # type: ignore[attr-defined]
    return torch.cat([m[:, :3, 3] / arm.scale, m[:, :3, 2], m[:, :3, 0]], dim=-1)


def verify_chain_urdf(joints: int, samples: int = 200, seed: int = 0) -> dict[str, float]:
    """Largest componentwise pose difference between the analytic chain and its URDF over ``samples``
    uniform joint vectors, through dcmik's URDF kinematics and through pytorch_kinematics (float64)."""
    arm = chain_arm(joints)
    text = chain_urdf(joints)
    q = torch.from_numpy(arm.sample_joints(samples, np.random.default_rng(seed)))
    ref = arm.forward_kinematics(q)
    as_urdf = urdf_arm_from_text(text, ee_link=EE_LINK)
    out = {"dcmik_urdf": float((as_urdf.forward_kinematics(q) - ref).abs().max())}
    if as_urdf.joint_names != arm.joint_names or as_urdf.lower != arm.lower or as_urdf.upper != arm.upper:
        raise AssertionError("the chain URDF's joints or limits differ from the analytic chain")
    if abs(as_urdf.scale - arm.scale) > 1e-12:
        raise AssertionError(f"the chain URDF's scale is {as_urdf.scale}, the chain's {arm.scale}")
    chain = build_pk_chain(text, EE_LINK)
    if list(chain.get_joint_parameter_names()) != list(arm.joint_names):
        raise AssertionError("pytorch_kinematics orders the chain URDF's joints differently")
    out["pytorch_kinematics"] = float((pk_poses(chain, arm, q) - ref).abs().max())
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--joints", type=int, required=True)
    ap.add_argument("--out", type=Path, default=None, help="write the URDF here")
    args = ap.parse_args(argv)
    if args.out is not None:
        with atomic_path(args.out) as tmp:
            tmp.write_text(chain_urdf(args.joints))
    diffs = verify_chain_urdf(args.joints)
    print(" ".join(f"{k}={v:.2e}" for k, v in diffs.items()))
    return 0 if max(diffs.values()) <= FK_TOLERANCE else 1


if __name__ == "__main__":
    sys.exit(main())
