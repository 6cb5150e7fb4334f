"""The PCC model of a soft arm as the kinematic prior of a residual model (``train --prior SPEC.json``).

The soft arm's counterpart of a URDF prior (:mod:`dcmik_cli.learning.residual`): the spec's
piecewise-constant-curvature kinematics (:mod:`dcmik_cli.geometry.pcc`) give the prior pose of a row of
tensions, the network learns what PCC leaves out (gravity, the payload, the rod's strain) as the same
position-and-rotation-vector residual, and :class:`~dcmik_cli.learning.residual.ResidualModel` composes the two.
:class:`PccPrior` has a URDF prior's interface: ``pose9`` (differentiable), ``jacobian`` (forward-mode
autograd through PCC's closed form, one pass per tension, batched), ``to_json`` (the spec, embedded in
the checkpoint as ``{"kind": "pcc", "spec": ..., "representation": ...}``). Its tendons must be the
data arm's, matched by name; positions are rescaled from the spec's length to the data arm's.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from dcmik_cli.errors import DcmikError, name_mismatch
from dcmik_cli.geometry.soft_spec import SoftSpec, read_spec, spec_from_json
from dcmik_cli.lazytorch import torch

PRIOR_KIND = "pcc"


@dataclass(frozen=True, eq=False)
class PccPrior:
    """The PCC kinematics of ``spec`` as a prior of a model arm (columns ``perm``, length ``scale`` m)."""

    spec: SoftSpec
    perm: tuple[int, ...]  # model arm column of each of the spec's tendons
    scale: float
    representation: str

    def _q(self, q: Any) -> Any:
        return q.to(torch.float64)[..., list(self.perm)]

    def pose9(self, q: Any) -> Any:
        """The prior's 9-vector ``(..., 9)`` in the model arm's lengths, float64, differentiable."""
        from dcmik_cli.geometry.pcc import PccModel

        R, p = PccModel(self.spec).tip(self._q(q))
        return torch.cat([p / self.scale, R[..., :, 2], R[..., :, 0]], -1)

    def jacobian(self, q: Any) -> tuple[Any, Any]:
        """``(pose (B, 9), J (B, 9, dof))`` float64 in the model arm's joint order and lengths."""
        q = q.detach().to(torch.float64)
        J = torch.func.vmap(torch.func.jacfwd(self.pose9))(q)
        return self.pose9(q), J

    def check_data(self, q: Any, pose: Any, data_arm: Any, what: str) -> None:
        """Refuse a dataset whose tensions lie beyond the spec's limits or whose tip lies beyond the
        rod's length (another unit, another arm): :func:`dcmik_cli.limits.check_fits`."""
        import numpy as np

        from dcmik_cli.limits import check_fits

        lo, hi = self.spec.limits()
        names = list(self.spec.joint_names)
        limits = (names, lo, hi, np.ones(len(names), bool), ["N"] * len(names))
        cols = np.asarray(q, dtype=np.float64)[:, list(self.perm)]
        check_fits(cols, limits, float(self.spec.length), pose, float(data_arm.scale), what)

    def to_json(self) -> dict[str, Any]:
        return {"kind": PRIOR_KIND, "spec": self.spec.to_json(), "representation": self.representation}


def _prior(spec: SoftSpec, arm: Any, what: str, representation: str) -> PccPrior:
    ours, theirs = list(arm.joint_names), list(spec.joint_names)
    why = name_mismatch(ours, theirs, "has no tendon {}", "has tendon {}, which the data's arm lacks")
    if why:
        raise DcmikError(f"{what} {why}; its tendons are matched to {arm.name}'s by name: {', '.join(ours)}")
    return PccPrior(spec, tuple(ours.index(n) for n in theirs), float(arm.scale), representation)


def load_pcc_prior(path: Any, arm: Any, what: str, representation: str) -> PccPrior:
    """``--prior SPEC.json``: the spec file's PCC model for a dataset of ``arm``."""
    return _prior(read_spec(path, what), arm, what, representation)


def pcc_prior_from_json(d: dict[str, Any], arm: Any, what: str, representation: str) -> PccPrior:
    """The PCC prior stored in a checkpoint (its spec checked as any spec is)."""
    return _prior(spec_from_json(d.get("spec"), f"{what}: the prior's spec"), arm, f"{what}: the prior", representation)
