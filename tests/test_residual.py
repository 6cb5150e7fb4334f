"""A learned residual over a kinematic prior (issue 20): the pose and Jacobian of the sum against finite
differences and against the prior and the network apart, training that reduces the error of a
non-geometric (transmission-error) arm, the checkpoint that embeds its prior, every solver taking it,
and the bad inputs (one line, exit 2, nothing written)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pytest
import torch
from cli_run import dcmik_in_process as cli
from test_urdf import UNSEEN_URDF

from dcmik_cli.data.datasets import read_dataset
from dcmik_cli.geometry.arms import urdf_arm_from_text
from dcmik_cli.geometry.kinematics import pose_errors
from dcmik_cli.geometry.units import matrix_to_quat
from dcmik_cli.learning.checkpoint import load_checkpoint, read_checkpoint_dict
from dcmik_cli.learning.model import ModelConfig, PoseModel
from dcmik_cli.learning.residual import ResidualModel, in_arm_lengths, load_prior, residual_targets
from dcmik_cli.solving.solvers.ops import input_gradient, jacobian

EE = "tool"
ARM_LENGTH = 0.6  # the measured arm's length: not the prior's (0.85 m), so the rescaling is exercised


def transmission(q: np.ndarray) -> np.ndarray:
    """The real joint angles: commanded plus two harmonics of it (a non-geometric error)."""
    return q + 0.003 * np.sin(2 * q) + 0.002 * np.cos(3 * q + 0.5)


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict:
    folder = tmp_path_factory.mktemp("residual")
    nominal = folder / "nominal.urdf"
    nominal.write_text(UNSEEN_URDF)
    arm = urdf_arm_from_text(UNSEEN_URDF, ee_link=EE)
    q = arm.sample_joints(3000, np.random.default_rng(0))
    with torch.no_grad():
        R, p = arm.end_effector(torch.from_numpy(transmission(q)))
    pose = np.concatenate([p.numpy() * arm.scale, matrix_to_quat(R.numpy())], 1)
    cols = {n: q[:, j] for j, n in enumerate(arm.joint_names)}
    cols.update({c: pose[:, k] for k, c in enumerate(("x", "y", "z", "qx", "qy", "qz", "qw"))})
    # the columns in another order than the URDF's: joints are matched by name
    order = ["j3", "j1", "j2", "j5", "j4", "x", "y", "z", "qx", "qy", "qz", "qw"]
    pacsv.write_csv(pa.table({k: cols[k] for k in order}), folder / "m.csv")
    return {"folder": folder, "nominal": nominal, "csv": folder / "m.csv", "arm": arm}


def _run(*args: str) -> None:
    """One dcmik command in this process (capsys is function-scoped: the module's fixtures call it directly)."""
    from dcmik_cli.cli.app import main

    try:
        main(list(args))
    except SystemExit as exc:
        assert not exc.code


def _train(files: dict, measured: Path) -> list[str]:
    """``dcmik train`` of a residual over the nominal URDF on the measured arm."""
    return ["train", "--data", str(measured), "--prior", str(files["nominal"]), "--prior-ee-link", EE]


@pytest.fixture(scope="module")
def measured(files: dict) -> Path:
    out = files["folder"] / "m.parquet"
    _run("gen-data", "--measurements", str(files["csv"]), "--arm-length", str(ARM_LENGTH), "--out", str(out))
    return out


@pytest.fixture(scope="module")
def trained(files: dict, measured: Path) -> Path:
    out = files["folder"] / "r.pt"
    _run(*_train(files, measured), "--blocks", "8", "--cells", "2", "--epochs", "12", "--out", str(out))
    return out


@pytest.fixture(scope="module")
def trained_mlp(files: dict, measured: Path) -> Path:
    """``train --cell mlp --prior``: the feed-forward network as the residual (issue 25)."""
    out = files["folder"] / "r-mlp.pt"
    _run(*_train(files, measured), "--cell", "mlp", "--width", "24", "--epochs", "12", "--out", str(out))
    return out


def _model(files: dict, measured: Path, cell: str) -> ResidualModel:
    ds = read_dataset(measured)
    torch.manual_seed(1)
    if cell == "mlp":  # the feed-forward net (issue 25) over the same prior: angles and plain values mixed
        config = ModelConfig(cell="mlp", width=7, depth=2, angles=(True, False, True, True, False), step_width=1)
    else:
        config = ModelConfig(cell=cell, blocks=4, cells=2, step_width=1)
    net = PoseModel(config).double()
    with torch.no_grad():
        for p in net.parameters():
            p.normal_(0, 0.3)
        net.set_normalisation(torch.zeros(1), torch.ones(1), torch.zeros(9), torch.full((9,), 0.01))
    return ResidualModel(net, load_prior(files["nominal"], EE, ds.arm)), ds


@pytest.mark.parametrize("cell", ["dcm", "rnn", "mlp"])
def test_pose_and_jacobian_against_finite_differences(files: dict, measured: Path, cell: str) -> None:
    model, ds = _model(files, measured, cell)
    q = torch.from_numpy(ds.q[:6])
    with torch.no_grad():
        y = model(q)
        prior = model.prior.pose9(q)
        net = model.net(q)
    # the composition written out: position moved, both axes turned by the rotation vector (first order)
    dp, d = net[:, :3], net[:, 3:6]
    z, x = prior[:, 3:6], prior[:, 6:9]
    want = torch.cat([prior[:, :3] + dp, z + torch.cross(d, z, dim=1), x + torch.cross(d, x, dim=1)], 1)
    assert torch.allclose(y, want, atol=1e-12)
    # the prior in the measured arm's lengths: the nominal URDF's own FK, rescaled
    arm = files["arm"]
    with torch.no_grad():
        ref = arm.forward_kinematics(q[:, [1, 2, 0, 4, 3]])  # the dataset's columns j3 j1 j2 j5 j4
    assert torch.allclose(prior[:, :3], ref[:, :3] * arm.scale / ARM_LENGTH, atol=1e-12)
    assert torch.allclose(prior[:, 3:], ref[:, 3:], atol=1e-12)
    eps = 1e-6
    eye = torch.eye(q.shape[1], dtype=torch.float64)
    with torch.no_grad():
        fd = torch.stack(
            [(model(q + eps * eye[k]) - model(q - eps * eye[k])) / (2 * eps) for k in range(q.shape[1])], -1
        )
    for mode in ("forward", "reverse"):
        y2, J = model.jacobian(q, mode)
        assert torch.allclose(y2, y, atol=1e-10)
        assert float((J - fd).abs().max()) < 1e-6 * max(1.0, float(fd.abs().max()))
    _, J_ops = jacobian(model, q)  # what lm calls
    assert torch.allclose(J_ops, fd, atol=1e-6)
    w = torch.randn(6, 9, dtype=torch.float64)
    _, g = input_gradient(model, q, lambda _y: w, torch.float64)  # what gradient calls
    assert torch.allclose(g, torch.einsum("bk,bkd->bd", w, fd), atol=1e-6)


def test_residual_targets_round_trip(files: dict, measured: Path) -> None:
    """The targets are the position difference and the rotation vector of R_meas R_priorᵀ: composed
    back onto the prior they give the measured pose to second order in the rotation (|δ|²/2)."""
    ds = read_dataset(measured)
    prior = load_prior(files["nominal"], EE, ds.arm)
    t = residual_targets(prior, ds.q[:200], ds.pose[:200])
    assert np.abs(t[:, 6:]).max() == 0.0
    angle = np.linalg.norm(t[:, 3:6], axis=1)
    assert 1e-4 < angle.max() < 0.05
    from dcmik_cli.learning.residual import compose

    with torch.no_grad():
        back = compose(prior.pose9(torch.from_numpy(ds.q[:200])), torch.from_numpy(t))
    pos, rot = pose_errors(back, torch.from_numpy(ds.pose[:200]))
    assert float(pos.max()) < 1e-12 and float(rot.max()) < angle.max() ** 2


def test_training_reduces_the_error_of_a_non_geometric_arm(files: dict, measured: Path, trained: Path) -> None:
    """A transmission error no URDF can express: the residual model is much closer to the arm than
    its prior, on rows it never trained on (the validation rows)."""
    ck = load_checkpoint(trained)
    assert isinstance(ck.model, ResidualModel)
    ds = read_dataset(measured)
    from dcmik_cli.learning.training import split_indices

    _, val = split_indices(len(ds), 0.1, 0)
    # the model's arm is the prior's length (its reach), the dataset's the measured arm's
    q, target = torch.from_numpy(ds.q[val]), torch.from_numpy(in_arm_lengths(ds.pose[val], ds.arm, ck.arm))
    with torch.no_grad():
        e_prior, _ = pose_errors(ck.model.prior.pose9(q), target)
        e_model, _ = pose_errors(ck.model(q.float()).double(), target)
    before, after = float(e_prior.median()) * ck.arm.scale * 1e3, float(e_model.median()) * ck.arm.scale * 1e3
    print(f"median position error: prior {before:.3f} mm, residual model {after:.3f} mm")
    assert after < 0.5 * before
    # the history's validation errors are of the whole pose (prior + net), as the solvers see it: the
    # epoch whose weights were kept
    last = ck.history[read_checkpoint_dict(trained)["train_config"]["early_stopping"]["best_epoch"] - 1]
    assert abs(last["val_pos_median"] * ck.arm.scale * 1e3 - after) < 0.01 * after
    assert last["val_rot_median"] < 0.02


def test_checkpoint_embeds_the_prior_and_info_shows_it(
    files: dict, trained: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    d = read_checkpoint_dict(trained)  # weights_only=True
    assert d["prior"]["urdf"] == UNSEEN_URDF and d["prior"]["ee_link"] == EE
    code, out, _ = cli(capsys, "info", str(trained))
    assert code == 0 and "kinematic prior" in out and "base_link -> tool" in out


@pytest.mark.parametrize("method", ["lm", "gradient"])
def test_solvers_take_the_residual_model(
    files: dict, trained: Path, measured: Path, method: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Open loop without a plant (the prior is known; success judged on the model), and with a plant."""
    targets = measured  # the measured poses themselves: reachable
    out = tmp_path / "sol.parquet"
    code, stdout, err = cli(
        capsys, "solve", "--model", str(trained), "--method", method, "--targets", str(targets), "--no-feedback",
        "--iterations", "30", "--out", str(out),
    )  # fmt: skip
    assert code == 0, err
    assert "judged on" in stdout and out.is_file()
    real = tmp_path / "real.py"
    real.write_text(
        "import numpy as np, torch\n"
        "from dcmik_cli.geometry.arms import urdf_arm_from_text\n"
        f"ARM = urdf_arm_from_text({UNSEEN_URDF!r}, ee_link='tool')\n"
        "def real(q):\n"
        "    q = q[:, [1, 2, 0, 4, 3]]\n"
        "    q = q + 0.003 * np.sin(2 * q) + 0.002 * np.cos(3 * q + 0.5)\n"
        "    R, p = ARM.end_effector(torch.from_numpy(q))\n"
        "    T = np.zeros((len(q), 4, 4)); T[:, 3, 3] = 1\n"
        "    T[:, :3, :3] = R.numpy(); T[:, :3, 3] = p.numpy() * ARM.scale\n"
        "    return T\n"
    )
    code, stdout, err = cli(
        capsys, "solve", "--model", str(trained), "--method", method, "--targets", str(targets),
        "--plant", f"{real}:real", "--iterations", "30", "--out", str(tmp_path / "plant.parquet"),
    )  # fmt: skip
    assert code == 0, err
    assert "plant queries" in stdout


def test_bad_priors(
    files: dict, measured: Path, trained: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "bad.pt"

    def bad(*args: str) -> str:
        code, _, err = cli(
            capsys,
            "train",
            "--data",
            str(measured),
            "--epochs",
            "1",
            "--blocks",
            "2",
            "--cells",
            "1",
            *args,
            "--out",
            str(out),
        )
        assert code == 2, err
        assert len(err.strip().splitlines()) == 1 and err.startswith("error: ")
        assert not out.exists()
        return err

    # another path of the URDF: its joints are not the data's
    assert "matched to" in bad("--prior", str(files["nominal"]), "--prior-ee-link", "side_tip")
    assert "--prior-ee-link" in bad("--prior", str(files["nominal"]), "--prior-ee-link", "nope")
    assert "--prior" in bad("--prior-ee-link", EE)
    bad("--prior", str(tmp_path / "missing.urdf"))
    (tmp_path / "broken.urdf").write_text("<robot name='x'><link")
    bad("--prior", str(tmp_path / "broken.urdf"))
    # a model of whole poses cannot become a residual
    whole = tmp_path / "whole.pt"
    code, _, err = cli(
        capsys, "train", "--data", str(measured), "--epochs", "1", "--blocks", "2", "--cells", "1", "--out", str(whole)
    )
    assert code == 0, err
    assert "whole poses" in bad("--prior", str(files["nominal"]), "--prior-ee-link", EE, "--init-from", str(whole))


def test_tampered_prior_is_refused(trained: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = read_checkpoint_dict(trained)
    for key, value in (("urdf", "<robot name='x'><link"), ("representation", "quaternion"), ("kind", "pickle")):
        bad = dict(d)
        bad["prior"] = {**d["prior"], key: value}
        path = tmp_path / f"{key}.pt"
        torch.save(bad, path)
        code, _, err = cli(
            capsys,
            "solve",
            "--model",
            str(path),
            "--pose",
            "0.3,0,0.3",
            "--no-feedback",
            "--out",
            str(tmp_path / "s.csv"),
        )
        assert code == 2 and len(err.strip().splitlines()) == 1, err
        assert not (tmp_path / "s.csv").exists()


def test_an_mlp_residual_trains_embeds_its_prior_and_solves(
    files: dict, measured: Path, trained_mlp: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--cell mlp`` with ``--prior``: a ResidualModel whose net is the MLP, closer to the
    transmission-error arm than its prior on the validation rows, and taken by ``lm``."""
    ck = load_checkpoint(trained_mlp)
    assert isinstance(ck.model, ResidualModel) and ck.model.net.config.cell == "mlp"
    assert ck.model.net.config.width == 24 and len(ck.model.net.config.angles) == 5
    assert read_checkpoint_dict(trained_mlp)["prior"]["ee_link"] == EE
    ds = read_dataset(measured)
    from dcmik_cli.learning.training import split_indices

    _, val = split_indices(len(ds), 0.1, 0)
    q, target = torch.from_numpy(ds.q[val]), torch.from_numpy(in_arm_lengths(ds.pose[val], ds.arm, ck.arm))
    with torch.no_grad():
        e_prior, _ = pose_errors(ck.model.prior.pose9(q), target)
        e_model, _ = pose_errors(ck.model(q.float()).double(), target)
    assert float(e_model.median()) < 0.5 * float(e_prior.median())
    # its Jacobian (the prior's plus the MLP's hand-written pass) against central differences
    model = ck.model.double()
    qd = q[:4]
    eye = torch.eye(qd.shape[1], dtype=torch.float64)
    eps = 1e-6
    with torch.no_grad():
        fd = torch.stack([(model(qd + eps * eye[k]) - model(qd - eps * eye[k])) / (2 * eps) for k in range(5)], -1)
    _, J = jacobian(model, qd)
    assert float((J - fd).abs().max()) < 1e-6 * max(1.0, float(fd.abs().max()))
    out = tmp_path / "sol.parquet"
    code, stdout, err = cli(
        capsys, "solve", "--model", str(trained_mlp), "--method", "lm", "--targets", str(measured), "--no-feedback",
        "--iterations", "30", "--out", str(out),
    )  # fmt: skip
    assert code == 0, err
    assert "judged on" in stdout and out.is_file()
