"""The bench's latency rows (``python -m pipelines.bench_latency --profile``, one round each) of several trees
in turns, and their medians: the rows, each dcmik row against roboticstoolbox's in the same run, and the
profile of one call (``call_profile``'s stages).

Run from the repository root; each TREE is a checkout with ``.venv`` linked in (``git archive REV | tar -x -C
DIR``), the model the bench's::

    .venv/bin/python reports/bench/studies/latency_turns.py OUT TURNS MODEL.pt TREE [TREE ...]

Each turn runs every tree once, in fresh processes, in the order given; ``OUT`` gets each run's JSON and
the load average after it (``load.txt``).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
from collections import defaultdict
from pathlib import Path


def run(out: Path, turns: int, model: str, trees: list[str]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    for turn in range(1, turns + 1):
        for tree in trees:
            name = Path(tree).name
            command = [f"{tree}/.venv/bin/python", "-m", "pipelines.bench_latency", "--panda-model", model]
            command += ["--repeats", "1", "--profile", "--json", str(out / f"{name}.{turn}.json")]
            subprocess.run(command, cwd=tree, env={**os.environ, "PYTHONPATH": tree}, capture_output=True, check=True)
            with open(out / "load.txt", "a") as f:
                f.write(f"{name} turn {turn}: {os.popen('uptime').read().strip()}\n")


def stages(s: dict[str, float]) -> dict[str, float]:
    """call_profile's stages as the report takes them apart (differences of the tight loops)."""
    return {
        "whole IK.solve": s["IK.solve"],
        "API": s["IK.solve"] - s["MetresSolve call"],
        "buffer, struct, result": s["MetresSolve call"] - s["kernel (ctypes call, C solve)"],
        "C solve": s["kernel (ctypes call, C solve)"] - s["empty ctypes call"],
        "ctypes call": s["empty ctypes call"],
    }


def summary(out: Path) -> None:
    rows: dict[tuple[str, ...], list[float]] = defaultdict(list)
    prof: dict[tuple[str, ...], list[float]] = defaultdict(list)
    for path in sorted(out.glob("*.json")):
        tree = path.name.split(".")[0]
        data = json.loads(path.read_text())
        for r in data["latency"]:
            rows[r["arm"], r["solver"], r["start"], tree].append(r["cpu_ms_per_call"])
        for p in data["latency_profile"]:
            for stage, us in stages(p["stages_us"]).items():
                prof[p["arm"], p["solver"], p["kind"], stage, tree].append(us)
    trees = list(dict.fromkeys(line.split()[0] for line in (out / "load.txt").read_text().splitlines()))
    print("CPU ms per call, median of the turns [each turn]")
    for key in sorted({k[:3] for k in rows}):
        cells = [f"{t} {statistics.median(rows[(*key, t)]):.4f} {rows[(*key, t)]}" for t in trees]
        print(f"{key[0]:13s} {key[1]:16s} {key[2]:7s}", "  ".join(cells))
    print("against roboticstoolbox in the same run, median [each turn]")
    for key in sorted({k[:3] for k in rows if k[1].startswith("dcmik")}):
        cells = []
        for t in trees:
            r = [a / b for a, b in zip(rows[(*key, t)], rows[key[0], "roboticstoolbox", key[2], t], strict=True)]
            cells.append(f"{t} {statistics.median(r):.2f}x [{' '.join(f'{x:.2f}' for x in r)}]")
        print(f"{key[0]:13s} {key[1]:16s} {key[2]:7s}", "  ".join(cells))
    print("one call taken apart (call_profile, CPU us per call), median of the turns")
    for key in dict.fromkeys(k[:4] for k in prof):  # the stages in call_profile's order
        print(f"{key[0]:13s} {key[1]:12s} {key[2]:6s} {key[3]:24s}", "  ".join(
            f"{t} {statistics.median(prof[(*key, t)]):5.1f}" for t in trees))  # fmt: skip


if __name__ == "__main__":
    folder, count, checkpoint, *checkouts = sys.argv[1:]
    run(Path(folder), int(count), checkpoint, checkouts)
    summary(Path(folder))
