"""``dcmik gen-data`` on bad input (docs/design.md §3): exit status 2, exactly one line on stderr, no output
file and no temporary file left behind.

Every case runs in a process of its own, so the exit status and the stderr bytes are what a user would
see (PyBullet's C-level prints and stray log lines included). Starting ``python -m dcmik_cli.cli.app``
costs seconds of torch import each time, so most cases run in children forked from one helper process
that imported dcmik once; a few cases also run through the real ``python -m`` entry point, and they
must give the same result as their forked twins.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CRUSTCRAWLER = str(REPO / "data" / "arms" / "crustcrawler4.urdf")

ONLY_FIXED_URDF = """<?xml version="1.0"?>
<robot name="rigid">
  <link name="base"/>
  <link name="a"/>
  <link name="b"/>
  <joint name="f1" type="fixed"><parent link="base"/><child link="a"/><origin xyz="0 0 0.2"/></joint>
  <joint name="f2" type="fixed"><parent link="a"/><child link="b"/><origin xyz="0.1 0 0"/></joint>
</robot>
"""

TRUNCATED_URDF = '<?xml version="1.0"?>\n<robot name="r"><link name="a"/><link name="b"/><joint name="j" '

ONE_JOINT = """<robot name="r">
  <link name="a"/><link name="b"/>
  <joint name="j" type="revolute">
    <parent link="a"/><child link="b"/><origin xyz="0 0 1"/>{limit}
  </joint>{extra}
</robot>
"""
LIMIT = '<limit lower="-1" upper="1" effort="1" velocity="1"/>'
INPUTS = {
    "rigid.urdf": ONLY_FIXED_URDF,
    "truncated.urdf": TRUNCATED_URDF,
    "garbage.urdf": "this is not <xml at all &&& \x01\n",
    # a joint names a link that the file does not declare
    "unknown_link.urdf": ONE_JOINT.format(limit=LIMIT, extra="").replace('child link="b"', 'child link="zz"'),
    # a revolute joint without <limit> (the URDF spec requires one; PyBullet refuses the file)
    "no_limit.urdf": ONE_JOINT.format(limit="", extra=""),
    # the path is fine, but a side-branch joint makes PyBullet refuse the file
    "pybullet_refuses.urdf": ONE_JOINT.format(
        limit=LIMIT,
        extra='\n  <link name="c"/>\n  <joint name="side" type="revolute"><parent link="a"/><child link="c"/></joint>',
    ),
}

# case id -> (arguments after `gen-data`, words the one stderr line must contain). {tmp} is the input
# folder and {out} the case's own output folder; `--out {out}/x.parquet` is added unless --out is given.
BAD = {
    "chain_0": (["--chain", "0"], "--chain"),
    "chain_negative": (["--chain", "-3"], "--chain"),
    "chain_and_urdf": (["--chain", "2", "--urdf", CRUSTCRAWLER], "exactly one"),
    "neither": (["--samples", "10"], "exactly one"),
    "missing_urdf": (["--urdf", "{tmp}/does-not-exist.urdf"], "not found"),
    "garbage_urdf": (["--urdf", "{tmp}/garbage.urdf"], "cannot parse"),
    "truncated_urdf": (["--urdf", "{tmp}/truncated.urdf"], "cannot parse"),
    "unknown_link_in_urdf": (["--urdf", "{tmp}/unknown_link.urdf"], "unknown child link 'zz'"),
    "revolute_without_limit": (["--urdf", "{tmp}/no_limit.urdf"], "no <limit>"),
    "pybullet_refuses": (
        ["--urdf", "{tmp}/pybullet_refuses.urdf", "--ee-link", "b"],
        "PyBullet cannot load the URDF: Joint",
    ),
    "unknown_ee_link": (["--urdf", CRUSTCRAWLER, "--ee-link", "no_such_link"], "no_such_link"),
    "only_fixed_joints": (["--urdf", "{tmp}/rigid.urdf"], "no movable joint"),
    "samples_0": (["--chain", "2", "--samples", "0"], "--samples"),
    "samples_not_a_number": (["--chain", "2", "--samples", "many"], "--samples"),
    "angle_scale_0": (["--chain", "2", "--angle-scale", "0"], "--angle-scale"),
    "angle_scale_1.5": (["--chain", "2", "--angle-scale", "1.5"], "--angle-scale"),
    "angle_scale_nan": (["--urdf", CRUSTCRAWLER, "--angle-scale", "nan"], "--angle-scale"),
    "ee_link_with_chain": (["--chain", "2", "--ee-link", "tool_link"], "--ee-link"),
    "unknown_option": (["--chain", "2", "--bogus"], "--bogus"),
    "missing_out": (["--chain", "2", "--out"], "--out"),  # --out without its value
    "out_is_a_directory": (["--chain", "2", "--samples", "5"], "directory"),
    "out_parent_is_a_file": (["--chain", "2", "--out", "{out}/blocker/x.parquet"], "cannot write"),
    "existing_out_kept": (["--chain", "2", "--samples", "0"], "--samples"),
}
# what a case's output folder holds before (and so after) its run
PRESET = {
    "out_is_a_directory": ["x.parquet"],
    "out_parent_is_a_file": ["blocker"],
    "existing_out_kept": ["x.parquet"],
}
GOOD = {
    "good_chain": ["--chain", "2", "--samples", "20"],
    "good_urdf": ["--urdf", CRUSTCRAWLER, "--samples", "20"],
}


# Reads [{"argv", "stdout", "stderr"}, ...] on stdin; runs each as `dcmik ARGV` in a forked child
# whose fds 1 and 2 go to the given files; prints the exit statuses as JSON.
FORK_HELPER = r"""
import json, os, sys, traceback
from dcmik_cli.cli.app import main
import dcmik_cli.geometry.arms.pybullet, yourdfpy  # imported once here rather than in every child

# one throwaway run so that typer's and rich's lazy imports happen here, not in every child
saved = os.dup(1), os.dup(2)
null = os.open(os.devnull, os.O_WRONLY)
os.dup2(null, 1); os.dup2(null, 2)
try:
    main(["gen-data", "--chain", "0", "--out", os.devnull])
except SystemExit:
    pass
sys.stdout.flush(); sys.stderr.flush()
os.dup2(saved[0], 1); os.dup2(saved[1], 2)

statuses = []
for case in json.load(sys.stdin):
    sys.stdout.flush(); sys.stderr.flush()
    pid = os.fork()
    if pid == 0:
        code = 1
        try:
            os.dup2(os.open(case["stdout"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC), 1)
            os.dup2(os.open(case["stderr"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC), 2)
            sys.argv = ["dcmik", *case["argv"]]
            try:
                main(case["argv"])
                code = 0
            except SystemExit as exc:  # as the interpreter does on an uncaught SystemExit
                if exc.code is None or isinstance(exc.code, int):
                    code = exc.code or 0
                else:
                    print(exc.code, file=sys.stderr)
            except BaseException:
                traceback.print_exc()
        finally:
            sys.stdout.flush(); sys.stderr.flush()
            os._exit(code)
    statuses.append(os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1]))
json.dump(statuses, sys.stdout)
"""


REAL = ["pybullet_refuses", "good_urdf"]  # also run through `python -m dcmik_cli.cli.app`


def env() -> dict[str, str]:
    return {**os.environ, "COLUMNS": "200", "PYTHONPATH": str(REPO)}


def start(args: list[str]) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, *args],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env(),
        cwd=REPO,
    )


def finish(proc: subprocess.Popen[str], stdin: str = "") -> subprocess.CompletedProcess[str]:
    out, err = proc.communicate(stdin, timeout=300)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("inputs")
    for name, text in INPUTS.items():
        (folder / name).write_text(text)
    return folder


def case_argv(case: str, inputs: Path, out_dir: Path) -> list[str]:
    args = BAD[case][0] if case in BAD else GOOD[case]
    args = [a.replace("{tmp}", str(inputs)).replace("{out}", str(out_dir)) for a in args]
    if "--out" not in args:
        args += ["--out", str(out_dir / "x.parquet")]
    return ["gen-data", *args]


def prepare(case: str, out_dir: Path) -> None:
    if case == "out_is_a_directory":
        (out_dir / "x.parquet").mkdir()
    elif case == "out_parent_is_a_file":
        (out_dir / "blocker").write_text("a file, not a folder")
    elif case == "existing_out_kept":
        (out_dir / "x.parquet").write_bytes(b"old contents")


Runs = dict[str, tuple[subprocess.CompletedProcess[str], Path]]


@pytest.fixture(scope="module")
def runs(inputs: Path, tmp_path_factory: pytest.TempPathFactory) -> Runs:
    """Every case run once in a forked child, and the REAL ones also through the real entry point
    (as ``real:CASE``): case -> (process, its own output folder)."""
    mktemp = tmp_path_factory.mktemp
    cases = [*BAD, *GOOD]
    out_dirs = {case: mktemp(f"out-{case}") for case in cases}
    real_dirs = {case: mktemp(f"real-{case}") for case in REAL}
    for case in cases:
        prepare(case, out_dirs[case])
    for case in REAL:
        prepare(case, real_dirs[case])

    logs = mktemp("logs")
    jobs = [
        {
            "argv": case_argv(case, inputs, out_dirs[case]),
            "stdout": str(logs / f"{i}.out"),
            "stderr": str(logs / f"{i}.err"),
        }
        for i, case in enumerate(cases)
    ]
    helper = start(["-c", FORK_HELPER])
    reals = {case: start(["-m", "dcmik_cli.cli.app", *case_argv(case, inputs, real_dirs[case])]) for case in REAL}
    done = finish(helper, json.dumps(jobs))
    assert done.returncode == 0, done.stderr
    results: Runs = {}
    for case, status, job in zip(cases, json.loads(done.stdout), jobs, strict=True):
        out, err = Path(job["stdout"]).read_text(), Path(job["stderr"]).read_text()
        results[case] = (subprocess.CompletedProcess(job["argv"], status, out, err), out_dirs[case])
    for case, proc in reals.items():
        results[f"real:{case}"] = (finish(proc), real_dirs[case])
    return results


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input(runs: Runs, case: str) -> None:
    proc, out_dir = runs[case]
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("error: ")
    assert BAD[case][1] in lines[0]
    assert "Traceback" not in proc.stdout + proc.stderr
    # neither the output nor a temporary file; whatever was there before is untouched
    assert sorted(p.name for p in out_dir.iterdir()) == PRESET.get(case, [])
    if case == "existing_out_kept":
        assert (out_dir / "x.parquet").read_bytes() == b"old contents"
    if case == "out_is_a_directory":
        assert list((out_dir / "x.parquet").iterdir()) == []


@pytest.mark.parametrize("case", list(GOOD))
def test_good_input_writes_the_file(runs: Runs, case: str) -> None:
    """The same route works (so the bad cases fail for their own reasons): exit 0, quiet stderr."""
    proc, out_dir = runs[case]
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    assert [p.name for p in out_dir.iterdir()] == ["x.parquet"]


@pytest.mark.parametrize("case", REAL)
def test_real_entry_point_agrees(runs: Runs, case: str) -> None:
    forked, forked_dir = runs[case]
    real, real_dir = runs[f"real:{case}"]
    assert real.returncode == forked.returncode
    assert real.stderr.replace(str(real_dir), "OUT") == forked.stderr.replace(str(forked_dir), "OUT")
    assert sorted(p.name for p in real_dir.iterdir()) == sorted(p.name for p in forked_dir.iterdir())
