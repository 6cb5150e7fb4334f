# ruff: noqa: E501 - the report's Markdown table rows and sentences read better unbroken
"""``make soft``'s measurements and README (pipelines/soft.mk): soft continuum arms learned from samples.

Subcommands (``python -m pipelines.soft_report SUB ...``; each writes one file, the make rules call them):

- ``prefix SPEC K --out F.json``: the spec of the first ``K`` segments (the curriculum stage of a long arm);
- ``refit INIT.pt DATA.parquet --out F.pt``: the prefix DCM with its output normalisation refitted to the
  whole arm's training rows (the curriculum's hand-over to ``train --init-from``);
- ``openloop SPEC HELD.parquet --model NAME=M.pt ... --out F.json``: the forward models' tip error on
  held-out samples (the rod's equilibrium is the truth): PCC (the spec's closed form) and each model;
- ``figure SPEC SOLUTION.parquet --out F.png``: the rod reaching its targets (the paper's Fig. 4: the
  centre line at the start and at the answer, the target, the base), from a fresh equilibrium;
- ``curves --model NAME=M.pt ... --out F.png``: validation tip error per epoch (training curves);
- ``report --dir OUT --arms A ... --settings S --out REPORT_DIR``: the README (and results.json) from
  everything above, the solution files and the logs of ``gen-data``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np

from pipelines.paper_report import cpu_model

TOL_MM = 1.0
MODELS = ("dcm", "res")  # the DCM (the paper's), the residual DCM over PCC
POLICIES = ("model-first", "per-step")
ROW_NAMES = {
    "pcc": "PCC",
    "dcm": "DCM",
    "res": "residual over PCC",
    "fd": "fd (model-free)",
    "scratch": "DCM from scratch",
}


def _models(pairs: list[str]) -> list[tuple[str, str]]:
    out = []
    for p in pairs:
        name, _, path = p.partition("=")
        out.append((name, path))
    return out


def prefix(spec: Path, k: int, out: Path) -> None:
    d = json.loads(spec.read_text())
    if not 1 <= k < len(d["segments"]):
        raise SystemExit(f"prefix: K must lie in 1..{len(d['segments']) - 1} for {spec}")
    d["segments"] = d["segments"][:k]
    d["name"] = f"{d.get('name', 'soft')}-first{k}"
    d["note"] = f"the first {k} segments of {spec}: the curriculum stage of its DCM"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(d, indent=1) + "\n")


def refit(init: Path, data: Path, out: Path, val_fraction: float = 0.1, seed: int = 0) -> None:
    """The curriculum's hand-over: the prefix DCM with its *output* normalisation refitted to the whole arm's
    training rows (the rows ``train --seed SEED`` trains on). ``train --init-from`` keeps a model's
    normalisation, fitted on the prefix's tips in the prefix's length; the whole arm's tips, in its own length,
    spread 2.5 to 10 times wider per component, so the kept one weighs the components wrongly and starts the
    outputs far off. The recurrent weights and the input normalisation (tensions in newtons, same units) stay."""
    import torch

    from dcmik_cli.data.datasets import read_dataset
    from dcmik_cli.learning.checkpoint import load_checkpoint, save_checkpoint
    from dcmik_cli.learning.training import split_indices

    ck = load_checkpoint(init)
    ds = read_dataset(data)
    if ck.arm.step_width != ds.arm.step_width or getattr(ck.model, "prior", None) is not None:
        raise SystemExit(f"refit: {init} is not a plain DCM of {data}'s step width")
    train_idx, _ = split_indices(len(ds), val_fraction, seed)
    pose = ds.pose[train_idx]
    m = ck.model
    m.set_normalisation(
        m.in_mean.clone(), m.in_std.clone(), torch.from_numpy(pose.mean(axis=0)), torch.from_numpy(pose.std(axis=0))
    )
    config = {**ck.train_config, "refit_output_on": str(data)}
    save_checkpoint(out, m, ck.arm, config, ck.history)


def _errors(p: np.ndarray, truth: np.ndarray, seconds: float) -> dict[str, float]:
    e = 1e3 * np.linalg.norm(p - truth, axis=1)
    return {
        "median_mm": float(np.median(e)),
        "p95_mm": float(np.percentile(e, 95)),
        "max_mm": float(e.max()),
        "seconds": seconds,
    }


def openloop(spec_path: Path, held: Path, models: list[str], out: Path) -> None:
    import torch

    from dcmik_cli.data.datasets import read_dataset
    from dcmik_cli.geometry.pcc import PccModel
    from dcmik_cli.geometry.soft_spec import read_spec
    from dcmik_cli.learning.checkpoint import load_checkpoint

    spec = read_spec(spec_path)
    ds = read_dataset(held)
    scale = float(ds.arm.scale)
    truth = ds.pose[:, :3] * scale
    q = torch.from_numpy(ds.q)
    rows: dict[str, Any] = {}
    t0 = time.perf_counter()
    with torch.no_grad():
        _, p = PccModel(spec).tip(q)
    rows["pcc"] = _errors(p.numpy(), truth, time.perf_counter() - t0)
    for name, path in _models(models):
        model = load_checkpoint(path).model
        t0 = time.perf_counter()
        with torch.no_grad():
            pose = model(q.float()).double().numpy()
        rows[name] = _errors(pose[:, :3] * scale, truth, time.perf_counter() - t0)
    out.write_text(json.dumps({"spec": str(spec_path), "samples": len(q), "rows": rows}, indent=1) + "\n")


def figure(spec_path: Path, solution: Path, n: int, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pyarrow.parquet as pq

    from dcmik_cli.geometry.cosserat import centre_lines
    from dcmik_cli.geometry.soft_spec import read_spec

    spec = read_spec(spec_path)
    t = pq.read_table(solution).to_pydict()
    # the targets shown: n of the farther-deflected half, spread around the clamp's axis
    tm = np.array(t["target_m"])
    far = np.flatnonzero(np.hypot(tm[:, 0], tm[:, 1]) >= np.median(np.hypot(tm[:, 0], tm[:, 1])))
    far = far[np.argsort(np.arctan2(tm[far, 1], tm[far, 0]))]
    pick = far[np.linspace(0, len(far) - 1, min(n, len(far))).round().astype(int)]
    n = len(pick)
    t = {k: [v[i] for i in pick] for k, v in t.items()}
    q = np.array(t["q"])
    lo, hi = spec.limits()
    start = centre_lines(spec, (0.5 * (lo + hi))[None])[0] * 1e3
    lines = centre_lines(spec, q) * 1e3
    target = np.array(t["target_m"]) * 1e3
    err = np.array(t["pos_err_m"]) * 1e3
    fig, axes = plt.subplots(1, n, figsize=(3.3 * n, 3.8), subplot_kw={"projection": "3d"})
    span = 0.6 * spec.length * 1e3
    for k, ax in enumerate(np.atleast_1d(axes)):
        # axes: z (along the clamp) to the right, x into the page, y (up, against gravity) up
        ax.plot(start[:, 2], start[:, 0], start[:, 1], color="0.45", ls="--", lw=1.5, label="start")
        ax.plot(lines[k, :, 2], lines[k, :, 0], lines[k, :, 1], color="tab:blue", lw=3, label="answer")
        ax.scatter(*target[k, [2, 0, 1]], color="tab:red", s=40, marker="x", label="target")
        ax.scatter(0, 0, 0, color="k", marker="s", s=30, label="clamp")
        ok = err[k] <= TOL_MM
        ax.set_title(
            f"{'reached' if ok else 'missed'}: {err[k]:.2f} mm, {t['plant_queries'][k]} move(s)",
            color="green" if ok else "red",
            fontsize=9,
        )
        ax.set_xlabel("z (mm)", fontsize=8)
        ax.set_ylabel("x (mm)", fontsize=8)
        ax.set_zlabel("y (mm, up)", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.set_xlim(0, 2 * span)
        ax.set_ylim(-span, span)
        ax.set_zlim(-span, span)
        if k == 0:
            ax.legend(fontsize=7, loc="upper left")
    method = json.loads(pq.read_schema(solution).metadata[b"dcmik"])
    fig.suptitle(
        f"{spec.name}: the rod's centre line (Cosserat equilibrium) at the start and at the answer, "
        f"{Path(str(method.get('model') or 'fd')).stem} in the loop ({method.get('plant_policy', '')})",
        fontsize=10,
    )
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)


def curves(models: list[str], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dcmik_cli.learning.checkpoint import read_checkpoint_dict

    fig, ax = plt.subplots(figsize=(7.0, 4.0))
    for name, path in _models(models):
        d = read_checkpoint_dict(path)
        scale = float(d["arm"]["scale"])
        med = [1e3 * h["val_pos_median"] * scale for h in d["history"]]
        ax.plot(range(1, len(med) + 1), med, label=name)
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("validation tip error, median (mm)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)


def _solution(path: Path) -> dict[str, Any] | None:
    if not path.is_file():
        return None
    import pyarrow.parquet as pq

    t = pq.read_table(path).to_pydict()
    meta = json.loads(pq.read_schema(path).metadata[b"dcmik"])
    moves = np.array(t["plant_queries"])
    err = 1e3 * np.array(t["pos_err_m"])
    solver = meta["solver"] if isinstance(meta["solver"], dict) else {}
    return {
        "targets": len(err),
        "success": float(np.mean(err <= TOL_MM)),
        "err_median_mm": float(np.median(err)),
        "err_p95_mm": float(np.percentile(err, 95)),
        "moves_median": float(np.median(moves)),
        "moves_p95": float(np.percentile(moves, 95)),
        "moves_max": int(moves.max()),
        "seconds": float(meta["seconds"]),
        "method": solver.get("method"),
        "policy": meta.get("plant_policy"),
    }


def _history(path: Path) -> dict[str, Any] | None:
    if not path.is_file():
        return None
    from dcmik_cli.learning.checkpoint import read_checkpoint_dict

    d = read_checkpoint_dict(path)
    h, scale = d["history"], float(d["arm"]["scale"])
    return {
        "epochs": len(h),
        "rows": d.get("train_config", {}).get("rows"),
        "seconds": float(sum(r["seconds"] for r in h)),
        "val_median_mm": 1e3 * h[-1]["val_pos_median"] * scale,
        "val_p95_mm": 1e3 * h[-1]["val_pos_p95"] * scale,
        "init_from": d.get("train_config", {}).get("init_from"),
        "prior": (d.get("prior") or {}).get("kind"),
    }


def _gen_seconds(log: Path) -> dict[str, Any] | None:
    """``gen-data``'s summary (rows, seconds) from its log."""
    if not log.is_file():
        return None
    text = log.read_text()
    rows = re.findall(r"│ rows\s*│\s*([0-9,]+)", text)
    secs = re.findall(r"│ seconds\s*│\s*([0-9.]+)", text)
    if not rows or not secs:
        return None
    return {"rows": int(rows[-1].replace(",", "")), "seconds": float(secs[-1])}


def _f(v: float | None, fmt: str = ".2f") -> str:
    return "—" if v is None else format(v, fmt)


def _verdict(ok: bool) -> str:
    return "**met**" if ok else "**missed**"


def _arm_results(folder: Path, arm: str) -> dict[str, Any]:
    d = folder / arm
    r: dict[str, Any] = {"arm": arm}
    f = d / "openloop.json"
    r["openloop"] = json.loads(f.read_text()) if f.is_file() else None
    r["loop"] = {}
    for m in MODELS:
        for p in POLICIES:
            r["loop"][f"{m}/{p}"] = _solution(d / f"loop-{m}-{p}.parquet")
    r["loop"]["fd"] = _solution(d / "loop-fd.parquet")
    r["models"] = {n: _history(d / f"{n}.pt") for n in ("prefix-dcm", "dcm", "scratch-dcm", "res")}
    r["gen"] = {n: _gen_seconds(d / f"{n}.parquet.log") for n in ("train", "held", "targets", "prefix-train")}
    return r


def goals(results: dict[str, dict[str, Any]]) -> list[str]:
    lines = ["## The goals", ""]
    t3 = results.get("tendon3")
    if t3 is not None:
        ol = t3["openloop"]
        if ol is not None and "dcm" in ol["rows"]:
            pcc, dcm = ol["rows"]["pcc"]["median_mm"], ol["rows"]["dcm"]["median_mm"]
            lines.append(
                f"- {_verdict(dcm <= pcc / 5)} — tendon3, open loop: the DCM's median tip error {dcm:.3f} mm is "
                f"1/{pcc / dcm:.1f} of PCC's {pcc:.2f} mm (goal ≤ 1/5)."
            )
        mf, fd = t3["loop"].get("dcm/model-first"), t3["loop"].get("fd")
        if mf is not None:
            lines.append(
                f"- {_verdict(mf['success'] >= 0.99 and mf['moves_median'] <= 3)} — tendon3 in the loop at 1 mm "
                f"(the DCM, model-first): {100 * mf['success']:.1f} % of {mf['targets']} targets (goal ≥ 99 %), "
                f"median {mf['moves_median']:g} moves (goal ≤ 3)."
            )
            if fd is not None:
                ratio = fd["moves_median"] / max(mf["moves_median"], 1e-12)
                lines.append(
                    f"- {_verdict(ratio >= 10)} — tendon3: {ratio:.1f}× fewer moves than `fd` (median "
                    f"{mf['moves_median']:g} against {fd['moves_median']:g}; goal ≥ 10×)."
                )
        ps = t3["loop"].get("dcm/per-step")
        if ps is not None:
            lines.append(
                f"- for the record, per-step (the paper's eq. 4, a move per search step): {100 * ps['success']:.1f} %, "
                f"median {ps['moves_median']:g} moves"
                + (f", {fd['moves_median'] / max(ps['moves_median'], 1e-12):.1f}× fewer than `fd`" if fd else "")
                + "."
            )
    tr = results.get("trunk10")
    if tr is not None:
        pre, dcm = tr["models"].get("prefix-dcm"), tr["models"].get("dcm")
        trained = dcm is not None and pre is not None and dcm["init_from"]
        if trained:
            lines.append(
                f"- {_verdict(True)} — trunk10 trains with the curriculum: the DCM of its first segments "
                f"({pre['epochs']} epochs, val median {pre['val_median_mm']:.2f} mm) initialises the full arm's "
                f"({dcm['epochs']} epochs, val median {dcm['val_median_mm']:.2f} mm)."
            )
        ol = tr["openloop"]
        if ol is not None and "scratch" in ol["rows"] and "dcm" in ol["rows"]:
            c, f = ol["rows"]["dcm"], ol["rows"]["scratch"]
            lines.append(
                f"- the curriculum against the same DCM trained from scratch for the same epochs on the whole arm, "
                f"held-out tip error median / p95: {c['median_mm']:.3f} / {c['p95_mm']:.3f} mm against "
                f"{f['median_mm']:.3f} / {f['p95_mm']:.3f} mm (the curriculum's stage adds {pre['epochs'] if pre else '?'} epochs on the "
                "five-segment prefix, which are cheaper: five recurrent steps instead of ten)."
            )
        for m in MODELS:
            s = tr["loop"].get(f"{m}/model-first")
            if s is not None:
                lines.append(
                    f"- {_verdict(s['success'] >= 0.95)} — trunk10 in the loop at 1 mm, {ROW_NAMES[m]} (model-first): "
                    f"{100 * s['success']:.1f} % of {s['targets']} targets (goal ≥ 95 %), median {s['moves_median']:g} moves."
                )
    return [*lines, ""]


def report(folder: Path, arms: list[str], settings: str, out: Path, commands: str = "") -> None:
    results = {a: _arm_results(folder, a) for a in arms}
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    machine = f"{platform.machine()}, {cpu_model()}, {os.cpu_count()} cores shared with other engineers' jobs"
    lines = [
        "# Soft continuum arms: a learned recurrent model where no URDF exists (`make soft`)",
        "",
        f"Generated by `pipelines/soft_report.py` from the files that `make soft` left under `{folder}/`, on "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} (commit {commit}; {machine}: seconds are indicative only). "
        f"The commands are the rules of `pipelines/soft.mk`; the settings of this run: {settings}.",
        "",
        "The arms: `data/soft/tendon3.json` (three 10 cm segments, nine tendons, mounted horizontally, gravity across the",
        "rod) and `data/soft/trunk10.json` (ten 5 cm segments tapering 15 → 6 mm, thirty tendons). The truth is the",
        "static Cosserat rod (`dcmik_cli/geometry/cosserat.py`), which also stands for the real arm as the plant",
        "(`--plant SPEC.json`). PCC is the piecewise-constant-curvature model of the same spec",
        "(`dcmik_cli/geometry/pcc.py`: no gravity, no strain). The DCM is the paper's, one segment (its three tensions)",
        "per recurrent step; the residual is a DCM trained on what PCC misses (`train --prior SPEC.json`). The long",
        "arm's DCM is trained with a curriculum over segments: a DCM of the spec's first segments",
        "(`pipelines.soft_report prefix`), then `train --init-from` it on the whole arm (dcmik has no `--curriculum`",
        "flag; `--init-from` takes a model of the same cell and step width and any joint count). `--init-from` keeps",
        "the model's normalisation, fitted on the prefix's tips in the prefix's length; the whole arm's tips spread",
        "2.5 to 10 times wider per component, so the hand-over (`pipelines.soft_report refit`) first refits the",
        "prefix DCM's *output* normalisation to the whole arm's training rows (weights and input normalisation kept).",
        "The DCM from scratch (same epochs, whole arm) is the control.",
        "",
        "**Targets are positions only.** The tendons run parallel to the rod, so they bend it and never twist it: the",
        "tip's roll about its tangent is not actuated, and tendon3's nine tensions give only six bending curvatures, so",
        "a full pose has no redundancy and an orientation off that six-dimensional set is unreachable. A tendon arm",
        "is asked for its tip's position; every target below is the tip of random tensions (reachable), held out from",
        "training, solved with `--position-only` at 1 mm and judged on the rod's equilibrium at the returned tensions.",
        "",
    ]
    if commands:
        lines += ["The commands, per arm (`make soft`; files under `" + f"{folder}/ARM/" + "`):", ""]
        lines += [f"- `{c.strip()}`" for c in commands.split("|") if c.strip()]
        lines += [""]
    lines += [
        "## Data",
        "",
        "| arm | file | rows | seconds (gen-data) | rows/s |",
        "|---|---|---|---|---|",
    ]
    for a, r in results.items():
        for n, g in r["gen"].items():
            if g is not None:
                lines.append(f"| {a} | {n} | {g['rows']:,} | {g['seconds']:.1f} | {g['rows'] / g['seconds']:,.0f} |")
    speed = [
        f"{a} {r['gen']['train']['rows']:,} rows in {r['gen']['train']['seconds']:.0f} s "
        f"({'met' if r['gen']['train']['seconds'] * 20000 / r['gen']['train']['rows'] <= 600 else 'missed'})"
        for a, r in results.items()
        if r["gen"].get("train")
    ]
    lines += [
        "",
        "The speed goal (20,000 samples in ≤ 10 minutes on two cores): "
        + ("; ".join(speed) or "not measured (no gen-data log)")
        + ". The solver is batched numpy over samples (4,096 rows a batch); its Python loop runs over the integration grid only.",
        "",
        "## Open loop: the forward model's tip error on held-out samples",
        "",
        "| arm | samples | PCC median / p95 (mm) | DCM median / p95 (mm) | residual over PCC median / p95 (mm) | PCC / DCM | DCM from scratch median / p95 (mm) |",
        "|---|---|---|---|---|---|---|",
    ]
    for a, r in results.items():
        ol = r["openloop"]
        if ol is None:
            lines.append(f"| {a} | not run | | | | | |")
            continue
        rows = ol["rows"]
        cell = {
            k: f"{_f(rows[k]['median_mm'], '.3f')} / {_f(rows[k]['p95_mm'], '.3f')}" if k in rows else "—"
            for k in ("pcc", "dcm", "res", "scratch")
        }
        ratio = rows["pcc"]["median_mm"] / rows["dcm"]["median_mm"] if "dcm" in rows else None
        lines.append(
            f"| {a} | {ol['samples']:,} | {cell['pcc']} | {cell['dcm']} | {cell['res']} | {_f(ratio, '.0f')}× | {cell['scratch']} |"
        )
    lines += [
        "",
        "## In the loop: the rod as the plant, success at 1 mm (position)",
        "",
        "*Moves* are the rows of tensions sent to the rod per target (`plant_queries`, every start's included).",
        "**model-first** (the default) searches on the model and moves the rod to its answers only, correcting the",
        "target with the measured tip (at most `--max-moves`); **per-step** is the paper's eq. 4, the rod measured",
        "at every search step. `fd` is the model-free baseline: damped Gauss–Newton on a forward-difference Jacobian",
        "of the rod (a move per tendon per Jacobian); it has no model, so no policy.",
        "",
        "| arm | row | policy | method | targets | success at 1 mm | error median / p95 (mm) | moves median / p95 / max | seconds |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for a, r in results.items():
        for key, s in r["loop"].items():
            row = ROW_NAMES[key.split("/")[0]]
            pol = key.split("/")[1] if "/" in key else "—"
            if s is None:
                lines.append(f"| {a} | {row} | {pol} | not run | | | | | |")
                continue
            lines.append(
                f"| {a} | {row} | {pol} | {s['method']} | {s['targets']} | {100 * s['success']:.1f} % | "
                f"{s['err_median_mm']:.3f} / {s['err_p95_mm']:.3f} | {s['moves_median']:g} / {s['moves_p95']:g} / {s['moves_max']} | {s['seconds']:.1f} |"
            )
    lines += [""]
    lines += goals(results)
    lines += [
        "## Training",
        "",
        "![training curves](curves.png)",
        "",
        "| arm | model | dataset rows (10 % held for validation) | epochs | initialised from | val tip error median / p95 (mm) | seconds |",
        "|---|---|---|---|---|---|---|",
    ]
    for a, r in results.items():
        for n, h in r["models"].items():
            if h is not None:
                lines.append(
                    f"| {a} | {n} | {_f(h['rows'], ',')} | {h['epochs']} | {h['init_from'] or '—'} | "
                    f"{h['val_median_mm']:.3f} / {h['val_p95_mm']:.3f} | {h['seconds']:.0f} |"
                )
    total = sum(
        sum(g["seconds"] for g in r["gen"].values() if g)
        + sum(h["seconds"] for h in r["models"].values() if h)
        + sum(s["seconds"] for s in r["loop"].values() if s)
        for r in results.values()
    )
    lines += [
        "",
        f"Seconds of every step above together (data, training, solves; not the figures): {total:.0f} s ({total / 60:.1f} min). "
        "The knobs' defaults (`SOFT_*` in `pipelines/soft.mk`: 20,000 samples, 100 epochs, 200 targets per arm) are sized "
        "to fit within about an hour on two shared cores; the steps are single-threaded, so two run side by side.",
        "",
        "## The rod reaching its targets",
        "",
        "The centre line of the rod (its Cosserat equilibrium, sagging under its weight) at the start (the middle of",
        "the tension limits, dashed) and at the answer (blue), the target (red cross): the DCM in the loop, model-first.",
        "",
    ]
    for a in arms:
        if (out / f"{a}-reach.png").is_file():
            lines += [f"![{a} reaching its targets]({a}-reach.png)", ""]
    out.mkdir(parents=True, exist_ok=True)
    (out / "README.md").write_text("\n".join(lines))
    (out / "results.json").write_text(json.dumps(results, indent=1) + "\n")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m pipelines.soft_report")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("prefix")
    p.add_argument("spec", type=Path)
    p.add_argument("k", type=int)
    p.add_argument("--out", type=Path, required=True)
    p = sub.add_parser("refit")
    p.add_argument("init", type=Path)
    p.add_argument("data", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p = sub.add_parser("openloop")
    p.add_argument("spec", type=Path)
    p.add_argument("held", type=Path)
    p.add_argument("--model", action="append", default=[])
    p.add_argument("--out", type=Path, required=True)
    p = sub.add_parser("figure")
    p.add_argument("spec", type=Path)
    p.add_argument("solution", type=Path)
    p.add_argument("--targets", type=int, default=4)
    p.add_argument("--out", type=Path, required=True)
    p = sub.add_parser("curves")
    p.add_argument("--model", action="append", default=[])
    p.add_argument("--out", type=Path, required=True)
    p = sub.add_parser("report")
    p.add_argument("--dir", type=Path, required=True)
    p.add_argument("--arms", nargs="+", required=True)
    p.add_argument("--settings", default="")
    p.add_argument("--commands", default="", help="the rules' commands, '|' between them")
    p.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    if a.cmd == "prefix":
        prefix(a.spec, a.k, a.out)
    elif a.cmd == "refit":
        refit(a.init, a.data, a.out)
    elif a.cmd == "openloop":
        openloop(a.spec, a.held, a.model, a.out)
    elif a.cmd == "figure":
        figure(a.spec, a.solution, a.targets, a.out)
    elif a.cmd == "curves":
        curves(a.model, a.out)
    else:
        report(a.dir, a.arms, a.settings, a.out, a.commands)


if __name__ == "__main__":
    main()
