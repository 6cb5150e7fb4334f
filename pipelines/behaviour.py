"""Behaviour before and after a refactor (must-show: the same columns and metadata for a set of
solves, wall time aside): record what a fixed set of ``dcmik`` commands and API calls write, at two
commits, and diff the records.

    python -m pipelines.behaviour models MODELS           # gen-data + train two tiny models, once
    python -m pipelines.behaviour record MODELS WORK A.json   # at commit A (git checkout A), then at B
    python -m pipelines.behaviour diff A.json B.json [--text]

``record`` runs every case in this one process (torch imported once): solves on the 3-joint chain and
PyBullet's Panda (``panda_hand``) with exact, lm, gradient (with and without feedback) and fd, restarts,
a sequence, a plant, .parquet / .json / .csv outputs and traces, two ``dcmik eval`` runs, five
``IK.solve`` calls, and (``BEHAVIOUR_ONLY=refusals``) bad input that must end in one line. It keeps each
output's columns (name, type), its metadata (flattened keys and values: a .json's ``NAME.meta.json`` or,
in the older layout, its inline ``dcmik``) and its values, the exit status and the printed lines; keys
and lines of wall time (seconds) are left out. Use the same MODELS and WORK paths at both commits
(metadata names them; checkpoints are format 1 since long before). ``diff`` prints, per case,
columns added, removed or retyped, metadata keys added, removed or changed, and per column how many
values differ and by how much at most; ``--text`` also diffs the printed lines. ``BEHAVIOUR_ONLY=a,b``
records only the cases named. Paths are split at spaces: MODELS, WORK and PyBullet's data folder must
have none.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("COLUMNS", "200")

from dcmik_cli.cli.app import main

BORDER = re.compile(r"^[\s─┌┐└┘┬┴├┤┼╭╮╰╯┏┓┗┛┳┻┡┩╇]*$")
TIMEY = re.compile(r"(^|_)(seconds|wall|time|elapsed|targets_per_s|per_s|duration|started|finished|date)($|_)")


def run(args: list[str]) -> dict[str, Any]:
    out, err = io.StringIO(), io.StringIO()
    code = 0
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            main(list(args))
        except SystemExit as exc:
            code = int(exc.code or 0) if not isinstance(exc.code, str) else 1
        except Exception as exc:  # a traceback: record it
            code = f"exception {type(exc).__name__}: {exc}"
    keep = []
    for line in (out.getvalue() + "\n" + err.getvalue()).splitlines():
        # progress bars, lines of wall time, and table borders (as wide as the widest cell, seconds too)
        if "━" in line or re.search(r"seconds|targets/s|\bs\b.*wall", line) or BORDER.match(line):
            continue
        if args[0] == "eval" and line.startswith("│"):  # the metrics table: its last column is seconds
            line = line.rsplit("│", 2)[0] + "│"
        keep.append(re.sub(r"\s+", " ", line.strip()))
    return {"args": args, "exit": code, "text": keep}


def flatten(value: Any, prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    if isinstance(value, dict):
        for k, v in value.items():
            key = f"{prefix}.{k}" if prefix else str(k)
            if TIMEY.search(str(k)):
                continue
            flat.update(flatten(v, key))
    elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
        for i, v in enumerate(value):
            flat.update(flatten(v, f"{prefix}[{i}]"))
    else:
        flat[prefix] = value
    return flat


def plain(values: Any) -> Any:
    if hasattr(values, "tolist"):
        values = values.tolist()
    return values


def read_parquet(path: Path) -> dict[str, Any]:
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    meta = {}
    for k, v in (table.schema.metadata or {}).items():
        key = k.decode()
        if key == "ARROW:schema":
            continue
        try:
            meta[key] = json.loads(v)
        except ValueError:
            meta[key] = v.decode(errors="replace")
    return {
        "columns": [[f.name, str(f.type)] for f in table.schema],
        "meta": flatten(meta),
        "values": {name: plain(table.column(name).to_pylist()) for name in table.column_names},
    }


def read_csv(path: Path) -> dict[str, Any]:
    import pyarrow.csv as pc

    table = pc.read_csv(path)
    return {
        "columns": [[f.name, str(f.type)] for f in table.schema],
        "meta": {},
        "values": {name: table.column(name).to_pylist() for name in table.column_names},
    }


def read_json(path: Path) -> dict[str, Any]:
    data = json.loads(path.read_text())
    meta: Any = {}
    if isinstance(data, dict) and "solutions" in data:  # the older layout
        meta, rows = data.get("dcmik", {}), data["solutions"]
        layout = "object{dcmik,solutions}"
    elif isinstance(data, list):
        rows, layout = data, "records"
        sidecar = path.with_name(path.stem + ".meta.json")
        if sidecar.exists():  # the metadata beside it: compared as the older inline "dcmik"
            meta = json.loads(sidecar.read_text())
            meta = meta.get("dcmik", meta) if isinstance(meta, dict) else meta
            layout = "records+meta.json"
    else:  # metrics.json and the like
        return {"columns": [], "meta": flatten(data), "values": {}, "layout": "object"}
    names: list[str] = []
    for row in rows:
        names += [k for k in row if k not in names]
    columns = [[n, sorted({type(r.get(n)).__name__ for r in rows})] for n in names]
    return {
        "columns": columns,
        "meta": flatten({"dcmik": meta}) if meta else {},
        "values": {n: [r.get(n) for r in rows] for n in names},
        "layout": layout,
    }


def read_output(path: Path) -> dict[str, Any]:
    if path.suffix == ".parquet":
        return read_parquet(path)
    if path.suffix == ".csv":
        return read_csv(path)
    if path.suffix == ".json":
        return read_json(path)
    return {"columns": [], "meta": {}, "values": {}, "bytes": path.stat().st_size}


def pybullet_panda() -> str:
    import pybullet_data

    return str(Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf")


def make_models(folder: Path) -> None:
    """Two tiny models (the chain's and the Panda's): 3,000 samples, 4 epochs, 8 x 2 cells."""
    folder.mkdir(parents=True, exist_ok=True)
    train, panda_data = "--epochs 4 --blocks 8 --cells 2 --seed 0", folder / "panda.parquet"
    steps = [
        f"gen-data --chain 3 --samples 3000 --seed 0 --out {folder / 'chain.parquet'}".split(),
        f"train --data {folder / 'chain.parquet'} --out {folder / 'chain.pt'} {train}".split(),
        f"gen-data --urdf {pybullet_panda()} --ee-link panda_hand --samples 3000 --seed 0 --out {panda_data}".split(),
        f"train --data {folder / 'panda.parquet'} --out {folder / 'panda.pt'} {train}".split(),
    ]
    for args in steps:
        r = run(args)
        print(args[0], r["exit"], *r["text"][-3:], sep="\n  ")
        if r["exit"] != 0:
            raise SystemExit(f"failed: {args}")


# (name, command with {urdf}, {plant}, {chain_pt}, {panda_pt}, {common} filled in, outputs)
CASES = [
    ("chain_exact", "solve --chain 3 --method exact --random 6 --restarts 0 --pos-tol 1e-3 {common} "
     "--out chain_exact.parquet --trace chain_exact_trace.parquet", "chain_exact.parquet chain_exact_trace.parquet"),
    ("chain_exact_restarts", "solve --chain 3 --method exact --random 6 --restarts 2 --lazy-restarts --pos-tol 1e-6 "
     "{common} --out chain_exact_r.parquet", "chain_exact_r.parquet"),
    ("chain_exact_seq", "solve --chain 3 --method exact --random 5 --sequential --restarts 1 --lazy-restarts "
     "--pos-tol 1e-3 {common} --out chain_seq.json", "chain_seq.json"),
    ("chain_lm", "solve --model {chain_pt} --method lm --random 6 --restarts 0 --pos-tol 1e-3 {common} "
     "--out chain_lm.parquet", "chain_lm.parquet"),
    ("chain_lm_restarts", "solve --model {chain_pt} --method lm --random 6 --restarts 2 --lazy-restarts "
     "--pos-tol 1e-3 {common} --out chain_lm_r.json", "chain_lm_r.json"),
    ("chain_gradient", "solve --model {chain_pt} --method gradient --random 6 --restarts 0 --pos-tol 1e-3 {common} "
     "--out chain_grad.parquet --trace chain_grad_trace.parquet --trace-q",
     "chain_grad.parquet chain_grad_trace.parquet"),
    ("chain_gradient_nofb", "solve --model {chain_pt} --method gradient --no-feedback --random 4 --restarts 0 "
     "--pos-tol 1e-3 {common} --out chain_grad_nofb.csv", "chain_grad_nofb.csv"),
    ("chain_fd", "solve --model {chain_pt} --method fd --random 6 --restarts 0 --pos-tol 1e-3 {common} "
     "--out chain_fd.parquet", "chain_fd.parquet"),
    ("panda_exact_poses", "solve {urdf} --method exact --pose 0.5,0.1,0.4,1,0,0,0 --pose 0.4,-0.2,0.5,0,1,0,0 "
     "--restarts 2 --lazy-restarts --pos-tol-m 1e-3 {common} --out panda_exact.json", "panda_exact.json"),
    ("panda_exact_random", "solve {urdf} --method exact --random 6 --restarts 0 --pos-tol-m 1e-4 {common} "
     "--out panda_exact_r.parquet", "panda_exact_r.parquet"),
    ("panda_exact_csv", "solve {urdf} --method exact --pose 0.5,0.1,0.4 --restarts 0 {common} --out panda_exact.csv",
     "panda_exact.csv"),
    ("panda_exact_plant", "solve {urdf} {plant} --method exact --random 4 --restarts 0 --pos-tol-m 1e-3 {common} "
     "--out panda_exact_plant.parquet", "panda_exact_plant.parquet"),
    ("panda_lm", "solve --model {panda_pt} --method lm --random 6 --restarts 1 --lazy-restarts --pos-tol-m 1e-3 "
     "{common} --out panda_lm.parquet", "panda_lm.parquet"),
    ("panda_lm_plant", "solve --model {panda_pt} {plant} --method lm --random 4 --restarts 0 --pos-tol-m 1e-3 "
     "{common} --out panda_lm_plant.parquet", "panda_lm_plant.parquet"),
    ("panda_gradient", "solve --model {panda_pt} --method gradient --random 4 --restarts 0 --pos-tol-m 1e-3 "
     "{common} --out panda_grad.json", "panda_grad.json"),
    ("panda_fd_plant", "solve --model {panda_pt} {plant} --method fd --random 4 --restarts 0 --pos-tol-m 1e-3 "
     "{common} --out panda_fd_plant.parquet", "panda_fd_plant.parquet"),
    ("panda_fd_urdf", "solve {urdf} --method fd --random 4 --restarts 0 --pos-tol-m 1e-3 {common} "
     "--out panda_fd_urdf.parquet", "panda_fd_urdf.parquet"),
    ("eval_chain", "eval --model {chain_pt} --out eval_chain --targets 6 --iterations 40 --seed 2 --restarts 0",
     "eval_chain/metrics.json"),
    ("eval_panda_plant", "eval --model {panda_pt} {plant} --out eval_panda --targets 4 --iterations 30 --seed 2 "
     "--methods lm,exact,fd --no-conditions", "eval_panda/metrics.json"),
]  # fmt: skip

# bad input: each ends in one line and exit 2 (the messages, rendered as flags, compared)
_CH = "solve --chain 3 --method exact --random 2 --iterations 5"
_M = "solve --model {chain_pt} --random 2"
REFUSALS = [
    "solve --urdf {panda} --method exact --random 2 --out r.parquet",
    "solve --urdf {panda} --ee-link nope --method exact --random 2 --out r.parquet",
    f"{_CH} --pos-tol -1 --out r.parquet",
    f"{_CH} --pos-tol-m -1 --out r.parquet",
    f"{_CH} --pos-tol 1e-3 --pos-tol-m 1e-3 --out r.parquet",
    "solve --chain 3 --method lm --random 2 --out r.parquet",
    f"{_CH} --iterations 0 --out r.parquet",
    f"{_CH} --out r.txt",
    "solve --chain 3 --method exact --pose 1,2 --out r.parquet",
    f"{_CH} --restarts -1 --out r.parquet",
    f"{_CH} --step-cap 2 --out r.parquet",
    f"{_CH} --damping -1 --out r.parquet",
    f"{_CH} --rot-tol 0 --out r.parquet",
    f"{_CH} --patience -1 --out r.parquet",
    f"{_CH} --lock 99 --out r.parquet",
    "solve --chain 3 --method bogus --random 2 --out r.parquet",
    f"{_M} --method gradient --eta 0 --out r.parquet",
    f"{_M} --method gradient --momentum 1.5 --out r.parquet",
    f"{_M} --method lm --jacobian-every 0 --out r.parquet",
    f"{_M} --method lm --plant nonexist.urdf --out r.parquet",
    "solve --chain 3 --method exact --out r.parquet",
    "solve --chain 3 --method exact --random 0 --out r.parquet",
    "train --data {data} --out x.pt --epochs 0",
    "train --data {data} --out x.pt --batch-size 0",
    "train --data {data} --out x.pt --val-fraction 1.5",
    "train --data {data} --out x.pt --cell bogus",
    "train --data {data} --out x.pt --blocks 0",
    "train --data {data} --out x.pt --lr -1",
    "eval --model {chain_pt} --out e --targets 0",
    "eval --model {chain_pt} --out e --methods bogus",
    "eval --model {chain_pt} --out e --iterations 0",
    "eval --model {chain_pt} --out e --restarts -1",
    "gen-data --chain 3 --samples 0 --out g.parquet",
    "gen-data --chain 0 --out g.parquet",
    "gen-data --chain 3 --angle-scale 0 --out g.parquet",
    "gen-data --out g.parquet",
]


def _fill(models: Path) -> dict[str, str]:
    panda = pybullet_panda()
    return {
        "panda": panda,
        "urdf": f"--urdf {panda} --ee-link panda_hand",
        "plant": f"--plant {panda} --plant-ee-link panda_hand",
        "chain_pt": str(models / "chain.pt"),
        "panda_pt": str(models / "panda.pt"),
        "data": str(models / "chain.parquet"),
        "common": "--seed 1 --iterations 80",
    }


def cases(models: Path) -> list[tuple[str, list[str], list[str]]]:
    """(name, args, output files) of every solve and eval case."""
    fill = _fill(models)
    return [(name, command.format(**fill).split(), outputs.split()) for name, command, outputs in CASES]


def refusal_cases(models: Path) -> list[tuple[str, list[str], list[str]]]:
    """(name, args, no outputs) of every refusal."""
    fill = _fill(models)
    rows = [command.format(**fill).split() for command in REFUSALS]
    return [(f"refuse_{i:02d}_{r[0]}", r, []) for i, r in enumerate(rows)]


def api_cases(models: Path) -> list[tuple[str, Any]]:
    import numpy as np

    from dcmik_cli.application.api import IK

    panda = pybullet_panda()
    poses = np.array([[0.5, 0.1, 0.4, 1, 0, 0, 0], [0.4, -0.2, 0.5, 0, 1, 0, 0]], dtype=float)
    common = {"iterations": 80, "seed": 1, "pos_tol_m": 1e-3}

    def chain_poses() -> np.ndarray:
        ik = IK.from_model(str(models / "chain.pt"))
        q = np.linspace(-0.3, 0.4, 2 * ik.dof).reshape(2, ik.dof)
        xyz, quat = ik.fk(q)
        return np.concatenate([xyz, quat], axis=1)

    return [
        (
            "api_panda_exact",
            lambda: IK.from_urdf(panda, ee_link="panda_hand").solve(
                poses, method="exact", restarts=1, lazy_restarts=True, **common
            ),
        ),
        (
            "api_panda_exact_one",
            lambda: IK.from_urdf(panda, ee_link="panda_hand").solve(poses[:1], method="exact", restarts=0, **common),
        ),
        (
            "api_chain_lm",
            lambda: IK.from_model(str(models / "chain.pt")).solve(chain_poses(), method="lm", restarts=0, **common),
        ),
        (
            "api_chain_gradient",
            lambda: IK.from_model(str(models / "chain.pt")).solve(
                chain_poses(), method="gradient", restarts=0, **common
            ),
        ),
        (
            "api_panda_lm",
            lambda: IK.from_model(str(models / "panda.pt")).solve(poses, method="lm", restarts=0, **common),
        ),
    ]


def record(models: Path, work: Path, dest: Path) -> None:
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    os.chdir(work)
    commit = subprocess.run(
        ["git", "-C", str(Path(__file__).resolve().parents[1]), "rev-parse", "--short", "HEAD"],
        capture_output=True,
        text=True,
    ).stdout.strip()
    rec: dict[str, Any] = {"commit": commit, "cases": {}}
    only = os.environ.get("BEHAVIOUR_ONLY")
    for name, args, outputs in [*cases(models), *refusal_cases(models)]:
        if only == "refusals" and not name.startswith("refuse_"):
            continue
        if only and only != "refusals" and name not in only.split(","):
            continue
        before = {p for p in work.rglob("*") if p.is_file()}
        r = run(args)
        r["outputs"] = {}
        for out in outputs:
            if out.endswith(".meta.json"):
                continue  # read with its .json
            p = work / out
            r["outputs"][out] = read_output(p) if p.exists() else None
        r["files"] = sorted(str(p.relative_to(work)) for p in work.rglob("*") if p.is_file() and p not in before)
        rec["cases"][name] = r
        print(name, r["exit"], flush=True)
    for name, call in api_cases(models):
        if only == "refusals":
            continue
        if only and name not in only.split(","):
            continue
        try:
            sol = call()
            fields = {
                k: plain(getattr(sol, k))
                for k in ("q", "converged", "pos_err_m", "rot_err", "xyz", "quat", "iterations")
            }
            fields["joint_names"] = list(sol.joint_names)
            r = {
                "args": [name],
                "exit": 0,
                "text": [],
                "files": [],
                "outputs": {
                    "api": {
                        "columns": [[k, type(v).__name__] for k, v in fields.items()],
                        "meta": {},
                        "values": {k: v for k, v in fields.items()},
                    }
                },
            }
        except Exception as exc:
            r = {
                "args": [name],
                "exit": f"exception {type(exc).__name__}: {exc}",
                "text": [],
                "files": [],
                "outputs": {},
            }
        rec["cases"][name] = r
        print(name, r["exit"], flush=True)
    kernels = {}
    for mod in ("fastcell", "fastkin"):
        try:  # the kernels' folder, or the package's top at commits before the layers
            try:
                m = __import__(f"dcmik_cli.kernels.{mod}", fromlist=["x"])
            except ImportError:
                m = __import__(f"dcmik_cli.{mod}", fromlist=["x"])
            kernels[mod] = (m.ops() is not None) if hasattr(m, "ops") else "no ops()"
        except Exception as exc:
            kernels[mod] = f"{type(exc).__name__}"
    rec["kernels"] = kernels
    dest.write_text(json.dumps(rec, default=str))
    print("kernels", kernels)


def numeric(values: list[Any]) -> list[float] | None:
    flat: list[float] = []

    def walk(v: Any) -> bool:
        if isinstance(v, bool):
            flat.append(float(v))
            return True
        if isinstance(v, (int, float)):
            flat.append(float(v))
            return True
        if v is None:
            flat.append(math.nan)
            return True
        if isinstance(v, list):
            return all(walk(x) for x in v)
        return False

    return flat if all(walk(v) for v in values) else None


def compare_values(a: list[Any], b: list[Any]) -> str | None:
    if a == b:
        return None
    na, nb = numeric(a), numeric(b)
    if na is None or nb is None or len(na) != len(nb):
        sa, sb = json.dumps(a)[:160], json.dumps(b)[:160]
        return f"differ (non-numeric or shape): {sa} -> {sb}"
    diffs = [abs(x - y) for x, y in zip(na, nb, strict=True) if not (math.isnan(x) and math.isnan(y)) and x != y]
    if not diffs:
        return None
    scale = max((abs(x) for x in na if not math.isnan(x)), default=1.0) or 1.0
    return f"{len(diffs)}/{len(na)} entries differ, max |d| {max(diffs):.3g} (max |a| {scale:.3g})"


def diff_output(a: dict[str, Any] | None, b: dict[str, Any] | None, show_text: bool) -> list[str]:
    if a is None or b is None:
        return [f"present: {a is not None} -> {b is not None}"] if (a is None) != (b is None) else []
    lines = []
    if a.get("layout") != b.get("layout"):
        lines.append(f"layout {a.get('layout')} -> {b.get('layout')}")
    ca, cb = [tuple(map(str, c)) for c in a["columns"]], [tuple(map(str, c)) for c in b["columns"]]
    if ca != cb:
        na, nb = [c[0] for c in ca], [c[0] for c in cb]
        added = [c for c in cb if c[0] not in na]
        removed = [c for c in ca if c[0] not in nb]
        retyped = [(x, y) for x in ca for y in cb if x[0] == y[0] and x != y]
        if added:
            lines.append(f"columns added {added}")
        if removed:
            lines.append(f"columns removed {removed}")
        if retyped:
            lines.append(f"columns retyped {retyped}")
        if not (added or removed or retyped):
            lines.append("column order changed")
    ma, mb = a["meta"], b["meta"]
    for k in sorted(set(ma) | set(mb)):
        if k not in ma:
            lines.append(f"meta + {k} = {json.dumps(mb[k])[:140]}")
        elif k not in mb:
            lines.append(f"meta - {k} (was {json.dumps(ma[k])[:140]})")
        elif ma[k] != mb[k]:
            va, vb = ma[k], mb[k]
            d = compare_values([va], [vb])
            if d:
                lines.append(f"meta ~ {k}: {json.dumps(va)[:120]} -> {json.dumps(vb)[:120]}")
    for k in a["values"]:
        if k in b["values"]:
            d = compare_values(a["values"][k], b["values"][k])
            if d:
                lines.append(f"values {k}: {d}")
    return lines


def diff(a_path: str, b_path: str, show_text: bool) -> None:
    A, B = (json.loads(Path(p).read_text()) for p in (a_path, b_path))
    print(f"# {A['commit']} -> {B['commit']}; kernels {A.get('kernels')} -> {B.get('kernels')}")
    for name in B["cases"]:
        if name not in A["cases"]:
            print(f"## {name}: only in B")
    for name in A["cases"]:
        if name not in B["cases"]:
            print(f"## {name}: only in A")
            continue
        ra, rb = A["cases"][name], B["cases"][name]
        lines = []
        if ra["exit"] != rb["exit"]:
            lines.append(f"exit {ra['exit']} -> {rb['exit']}")
        if show_text and ra["text"] != rb["text"]:
            import difflib

            lines += ["text " + t for t in difflib.unified_diff(ra["text"], rb["text"], lineterm="", n=0)][2:]
        for out in sorted(set(ra["outputs"]) | set(rb["outputs"])):
            for line in diff_output(ra["outputs"].get(out), rb["outputs"].get(out), show_text):
                lines.append(f"{out}: {line}")
        fa, fb = set(ra.get("files", [])), set(rb.get("files", []))
        if fa != fb:
            lines.append(f"files + {sorted(fb - fa)} - {sorted(fa - fb)}")
        print(f"## {name}: {'same' if not lines else ''}")
        for line in lines:
            print("   ", line)


if __name__ == "__main__":
    if sys.argv[1] == "models":
        make_models(Path(sys.argv[2]).resolve())
    elif sys.argv[1] == "record":
        record(Path(sys.argv[2]).resolve(), Path(sys.argv[3]).resolve(), Path(sys.argv[4]).resolve())
    else:
        diff(sys.argv[2], sys.argv[3], "--text" in sys.argv)
