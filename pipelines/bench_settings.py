"""The bench's settings (`make bench`, pipelines/bench.py): the arms, the targets' seeds and every dcmik
solver setting, in one place that the bench, its report and its tests read.

Where a setting differs from SolveConfig's defaults it was chosen on validation targets
(:data:`VALIDATION_SEED`, never the bench's own :data:`TARGET_SEED`), and the bench measures the
alternatives of :data:`SETTING_CHOICES` again on them in every run (the report's "How the settings were
chosen").
"""

from __future__ import annotations

from dataclasses import fields
from typing import Any

from dcmik_cli.geometry.arms import Arm
from dcmik_cli.solving.solvers import SolveConfig
from pipelines.bench_ik import TIGHT_POS_M, TIGHT_ROT, dcmik_label, dcmik_solvers

PANDA_URDF = "franka_panda/panda.urdf"
PANDA_EE = "panda_hand"
TARGET_SEED = 2016  # gen-data trains on seed 0: different joint vectors from any training row
SCALING_JOINTS = (5, 10, 20, 40, 80)


def dcmik_settings(per_method: dict[str, dict[str, Any]], **common: Any) -> dict[str, SolveConfig]:
    """``dcmik-<method>`` -> its settings, for every method of :func:`bench_ik.dcmik_solvers` (a method
    without an entry in ``per_method`` runs with ``common`` and SolveConfig's defaults)."""
    return {dcmik_label(m): SolveConfig(method=m, **{**common, **per_method.get(m, {})}) for m in dcmik_solvers()}


# dcmik solver settings (docs/design.md §6); restarts add uniform random starts to the middle-of-limits one.
# Where they differ from SolveConfig's defaults they were chosen on validation targets (VALIDATION_SEED,
# never the bench's own), and the bench measures the alternatives again on them in every run
# (`settings_section`, the report's "How the settings were chosen").
GRADIENT = {"iterations": 200, "eta": 0.5, "momentum": 0.5}
# gradient on the Panda: its metric taken afresh every iteration (the step reads its gradient off that
# Jacobian: no back-propagation pass), and a fresh metric is never stale, so it bears less damping (ε) and
# a larger step cap than one kept for 10 iterations; restarts lazy as lm's. On validation targets (300,
# seed 77) this reached 100 % in 2.07 s against 98.7 % in 4.26 s with GRADIENT (the earlier Panda setting:
# metric every 10, η 0.5, μ 0.5, eager restarts); the bench measures the comparison again in every run.
PANDA_GRADIENT = {
    "iterations": 200,
    "eta": 0.8,
    "momentum": 0.3,
    "metric_every": 1,
    "damping": 1e-3,
    "step_cap": 0.2,
    "lazy_restarts": True,
    "patience": 5,
}
# lm on the Panda: restart rows wait until their target's first start stalls, and a row stalls after 5
# iterations without a 10 % gain (eager restarts ran four rows per target from the first iteration)
LM_RESTARTS = {"lazy_restarts": True, "patience": 5}
# lm on the Panda: starts ranked by the learned model from a pool of 4,096 joint vectors
# (`start_pool`: start 0 the nearest by the model's pose, restarts the next ones) and a fresh Jacobian
# every 6 accepted steps, Broyden-updated from the measured pose between. From a start near its target the
# secant stays good: on validation targets (1,000, seed 77, 1 thread, CPU seconds in one process) the
# earlier setting (no pool, K = 1) reached 99.5 % in 3.45 s with 25.1 model Jacobians per target; pool
# 4,096 with K = 4 / 6 / 8: 99.8 % 1.62 s / 99.9 % 1.41 s / 99.6 % 1.50 s (5.0 / 4.0 / 3.6 Jacobians),
# pool 2,048 with K = 6 99.8 % 1.43 s. (Before the pool, K = 3 lost success: 98.7 % against K = 1's
# 99.3 % on 300 targets.) The bench measures the comparison again in every run (README).
LM_JACOBIAN_EVERY = 6
LM_START_POOL = 4096
# exact on the Panda and the UR5: the compiled loop makes restart rows cheap, so 7 of them that
# sleep until the first start stalls (5 iterations without a 10 % gain). On validation targets (1,000,
# seed 77) this reached 100 % at both standards on both arms in about 0.2 s; the earlier setting (50
# iterations, 3 eager restarts) 99.4 % / 98.7 % (Panda) and 98.6 % / 98.3 % (UR5).
EXACT = {"iterations": 200, "restarts": 7, "lazy_restarts": True, "patience": 5}
PANDA_SETTINGS = dcmik_settings(
    {
        "exact": EXACT,
        "lm": {"iterations": 100, "jacobian_every": LM_JACOBIAN_EVERY, "start_pool": LM_START_POOL, **LM_RESTARTS},
        "gradient": PANDA_GRADIENT,
        "fd": {"iterations": 50},
    },
    restarts=3,
    seed=1,
)
# one call per target (the latency table): the lm row's settings without its start pool, which pays for a
# batch from far starts (per call it would put 4,096 joint vectors through the model, about 0.1 s, for a
# start that is given; the API's compiled one call per solve takes none: fast_exact.MetresSolve). Near a
# seed its Broyden updates stay (a fresh Jacobian every 6 accepted steps); from a random start a fresh one
# every step, which keeps the success: on validation targets (300, seed 77, one IK.solve per target, CPU
# ms per call on the shared 2-core host) near K = 1 / 3 / 6 / 10: 100 % each, 0.095 / 0.062 / 0.057 / 0.056
# ms; random K = 1 / 3 / 6 / 10: 100 / 99.0 / 97.0 / 84.0 %, 0.78 / 0.54 / 0.54 / 0.66 ms
LATENCY_LM = {"near": {"start_pool": 0}, "random": {"start_pool": 0, "jacobian_every": 1}}
# lm begun at the exact solve's answer on the arm's kinematics (--exact-start): from either start the learned
# solve then begins near its answer, so it takes the near row's settings at both
LATENCY_LM_EXACT_START = {kind: {**LATENCY_LM["near"], "exact_start": True} for kind in LATENCY_LM}
# exact, one call per target: 3 lazy restarts (IK.solve's default) where the batch rows wake 7. Near a seed
# none wakes; from a random start the first start's stall wakes them all at once, and 3 keep the success at
# fewer rows: on validation targets (500, seed 77, one IK.solve per target) Panda 100 % at both, 34.1 against
# 43.5 rows measured per target, UR5 100 % at both, 33.3 against 41.3 (patience 3: 32.4-32.9, also 100 %)
LATENCY_EXACT = {"restarts": 3}
UR5_SETTINGS = {"dcmik-exact": SolveConfig(method="exact", seed=1, **EXACT)}  # no learned UR5 model yet


def user_config(method: str) -> SolveConfig:
    """``method`` as ``dcmik solve`` and ``IK.solve`` run it for a user who sets nothing: every field at its
    ``user_default`` (3 lazy restarts where SolveConfig's own default is one start)."""
    given = {f.name: f.metadata["user_default"] for f in fields(SolveConfig) if "user_default" in f.metadata}
    return SolveConfig(method=method, **{k: v for k, v in given.items() if k != "method"})


# `dcmik solve --method exact` as a user runs it (>= 99 % without `--restarts`)
DEFAULT_LABEL = "dcmik-exact-default"
DEFAULT_SETTINGS = {DEFAULT_LABEL: user_config("exact")}  # a row beside the Panda's and the UR5's
CHAIN_ITERATIONS = 50  # the 40-joint learned rows are judged "within 50 iterations"
CHAIN_SETTINGS = dcmik_settings(
    {
        "exact": {"iterations": CHAIN_ITERATIONS},
        "lm": {"iterations": CHAIN_ITERATIONS},
        # 120 joint values: the Jacobian turns faster along the path than on 7, so the metric is taken
        # every 3 iterations (at no extra pass: the step after a refresh reads its gradient off it)
        "gradient": {**GRADIENT, "iterations": CHAIN_ITERATIONS, "metric_every": 3, "eta": 0.7},
        "fd": {"iterations": CHAIN_ITERATIONS},
    },
    restarts=0,
    seed=1,
)
TRAIN_ROUNDS = 3  # turns of the training-throughput models (bench_train.py --rounds)
VALIDATION_SEED = 77  # the targets the settings were chosen on (the bench's own: TARGET_SEED)
# the alternatives the bench measures again on validation targets: arm -> (method, overrides, targets)
SETTING_CHOICES: dict[str, tuple[tuple[str, dict[str, Any]], ...]] = {
    "franka_panda": (
        ("lm", {"lazy_restarts": False, "patience": 10}),
        ("lm", {"lazy_restarts": True, "patience": 10}),
        ("lm", {"lazy_restarts": True, "patience": 5}),
        ("lm", {"start_pool": 0, "jacobian_every": 1}),  # the earlier setting: the loop's starts, K = 1
        ("lm", {"jacobian_every": 1}),  # the pool alone
        # GRADIENT, the earlier setting: a metric kept for 10 iterations, the default ε and cap, eager restarts
        (
            "gradient",
            {
                "metric_every": 10,
                "eta": 0.5,
                "momentum": 0.5,
                "damping": 1e-2,
                "step_cap": 0.05,
                "lazy_restarts": False,
                "patience": 10,
            },
        ),
        ("gradient", {"damping": 1e-2, "step_cap": 0.05}),  # a fresh metric with the default ε and cap
        ("gradient", {"lazy_restarts": False, "patience": 10}),
        ("gradient", {"damping": 1e-3, "step_cap": 0.2, "lazy_restarts": True}),
    ),
    "chain40": (
        ("gradient", {"metric_every": 10, "eta": 0.5}),
        ("gradient", {"metric_every": 5, "eta": 0.7}),
        ("gradient", {"metric_every": 3, "eta": 0.7}),
    ),
}
SETTING_TARGETS = {"franka_panda": 300, "chain40": 200}
TIGHT_METHODS = ("exact", "lm")  # the tight-tolerance rows (Panda)
JACOBIAN_EVERY = (1, 3, LM_JACOBIAN_EVERY)  # lm's Jacobian refresh periods compared on the Panda
JACOBIAN_EVERY_TARGETS = 200


def tight_label(name: str) -> str:
    """The bench's name of a tight-tolerance row: ``dcmik-exact`` -> ``dcmik-exact-tight``."""
    return f"{name}-tight"


def tight_settings(arm: Arm, settings: dict[str, SolveConfig]) -> dict[str, SolveConfig]:
    """The tight-tolerance rows: :data:`TIGHT_METHODS` of ``settings`` solving to 1e-5 m (in ``arm``'s arm
    lengths: ``1e-5 / arm.scale``) and 1e-4 rad, everything else unchanged."""
    tol = {"pos_tol": TIGHT_POS_M / arm.scale, "rot_tol": TIGHT_ROT}
    return {
        tight_label(dcmik_label(m)): SolveConfig(
            **{**settings[dcmik_label(m)].to_json(), "lock": tuple(settings[dcmik_label(m)].lock), **tol}
        )
        for m in TIGHT_METHODS
        if dcmik_label(m) in settings
    }
