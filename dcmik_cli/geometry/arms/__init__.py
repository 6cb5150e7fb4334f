"""Arm kinds (docs/design.md §1): one module per kind, each registering one :class:`Arm` subclass.

Importing this package imports every module in it, so adding an arm kind is adding one module whose
class is decorated with :func:`register_arm_kind`; :data:`ARM_KINDS` maps the ``kind`` of the ``ARM``
JSON object to its class, and :func:`check_arm_json` checks a raw ``ARM`` object (docs/design.md §2.1)
read from a file before :meth:`Arm.from_json` builds anything from it. :mod:`dcmik_cli.geometry.arms.pybullet`
(PyBullet's poses of URDF arms, the reference) is no kind and is imported where it is used: loading
PyBullet's C module costs every command that does not need it.
"""

from __future__ import annotations

import importlib
import os
import pkgutil

from dcmik_cli.errors import DcmikError, ref
from dcmik_cli.geometry.arms.base import ARM_KINDS, Arm, check_arm_json, geometric_jacobian, register_arm_kind
from dcmik_cli.geometry.arms.chain import CHAIN_LIMITS, ChainArm, chain_arm
from dcmik_cli.geometry.arms.urdf import (
    MOVABLE_TYPES,
    JointSpec,
    UrdfArm,
    pybullet_data_path,
    resolve_urdf_path,
    urdf_arm_from_text,
)
from dcmik_cli.geometry.arms.urdf import urdf_arm as urdf_file_arm

NOT_KINDS = ("pybullet",)  # modules of this package that register no kind
for _module in pkgutil.iter_modules(__path__):
    if _module.name not in NOT_KINDS:
        importlib.import_module(f"{__name__}.{_module.name}")


def urdf_arm(path: str | os.PathLike[str], ee_link: str | None = None, base_link: str | None = None) -> UrdfArm:
    """``--urdf PATH``: a URDF file (or a PyBullet data path), or a calibrated arm's ``.json``
    (:mod:`dcmik_cli.geometry.arms.calibrated`: its URDF plus its joints' terms)."""
    if str(path).lower().endswith(".json"):
        from dcmik_cli.geometry.arms.calibrated import calibrated_arm

        return calibrated_arm(path, ee_link=ee_link, base_link=base_link)
    return urdf_file_arm(path, ee_link=ee_link, base_link=base_link)


def build_arm(
    chain: int | None = None, urdf: str | None = None, ee_link: str | None = None, base_link: str | None = None
) -> Arm:
    """The arm named by ``chain`` (joints of the paper's chain) or ``urdf`` (a path, with optional
    ``ee_link`` and ``base_link``): exactly one of the two."""
    if (chain is None) == (urdf is None):
        raise DcmikError(f"give exactly one of {ref('chain')} N and {ref('urdf')} PATH")
    if chain is not None:
        if ee_link is not None or base_link is not None:
            raise DcmikError(f"{ref('ee_link')} and {ref('base_link')} apply to {ref('urdf')} arms only")
        return chain_arm(chain)
    assert urdf is not None
    return urdf_arm(urdf, ee_link=ee_link, base_link=base_link)


__all__ = [
    "ARM_KINDS",
    "CHAIN_LIMITS",
    "MOVABLE_TYPES",
    "Arm",
    "ChainArm",
    "JointSpec",
    "UrdfArm",
    "build_arm",
    "chain_arm",
    "check_arm_json",
    "geometric_jacobian",
    "pybullet_data_path",
    "register_arm_kind",
    "resolve_urdf_path",
    "urdf_arm",
    "urdf_arm_from_text",
]
