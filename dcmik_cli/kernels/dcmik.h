/* dcmik.h: the C interface of dcmik's plain library, what a controller links against.
 *
 * The library is libdcmik_fastkin.so, built from fastkin.cpp and dcmik_model.cpp with -DDCMIK_PLAIN, no torch
 * (python -m dcmik_cli.kernels.fastkin builds it and prints nothing else; dcmik_cli.kernels.fastkin.plain_folder()
 * is where it lies). examples/solve_one.c shows the whole use: open a model file, solve one pose, close it.
 *
 * Units: positions in metres, orientations as unit quaternions x, y, z, w (any non-zero length: normalised),
 * joints in radians (metres for a prismatic joint), errors in metres and radians. A model file is what
 * `dcmik export --out FILE.safetensors` writes for a gated model (dcm or lstm) of an arm with a serial chain:
 * its `solve.*` tensors (docs/design.md §2.2a) hold the arm, the model and the settings of
 * `dcmik solve --method lm` with its defaults; dcmik_model_solve gives the joints that solve gives, to the bit
 * (tests/test_c_example.py).
 *
 * Ownership: dcmik_model_open copies what it needs out of the file (the file may change or go afterwards);
 * the model belongs to the caller until dcmik_model_close. Every array argument is the caller's, read or
 * written during the call only.
 *
 * Threads: a model is read-only once open: several threads may solve with one model at once (each call
 * allocates its own working memory). Closing it while a call runs is the caller's error.
 *
 * Return codes of dcmik_model_solve: 0 solved (converged or not: compare the errors with your tolerance),
 * 1 refused by a check (a non-finite or absurd number, a zero quaternion, a target beyond the arm's reach,
 * a start outside the joint limits: what `dcmik solve` would refuse or warn about), 2 bad arguments (a null
 * pointer where an array is needed).
 */
#ifndef DCMIK_H
#define DCMIK_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* ---- the model file API (the plain library only) -------------------------------------------------------- */

typedef struct dcmik_model dcmik_model;

/* Opens the .safetensors file at `path` and reads its `solve.*` group. Returns the model, or NULL with a
 * one-line reason in `err` (at most `errlen` bytes with its terminating 0; `err` may be NULL): the file is
 * unreadable or not a regular file, not a safetensors file (a bounded JSON header: depth 64, a million
 * values, no key twice), a tensor's dtype, shape or byte range is wrong (the tensors back to back), the
 * group is not the file's own model (its sizes, settings or arrays out of range, its arrays not the file's
 * weights), or the file has no `solve.*` group (a model the C solve cannot run: its header's metadata says
 * why). Never blocks on a FIFO; reads nothing outside the file. */
dcmik_model* dcmik_model_open(const char* path, char* err, size_t errlen);

/* The number of joint values of the model's arm (the length of `start` and `q_out`); -1 for NULL. */
int64_t dcmik_model_dof(const dcmik_model* model);

/* Solves one target pose `pose` = x, y, z (metres), qx, qy, qz, qw from `start` (dof joint values, or NULL:
 * the file's default start). Writes the joints to `q_out` (dof values) and, where not NULL, the pose they
 * reach (7 values, as `pose`) to `achieved7`, the position error (metres) to `pos_err_m` and the orientation
 * error (radians) to `rot_err_rad`. Returns 0, 1 or 2 (above); on 1 or 2 nothing is written. */
int64_t dcmik_model_solve(const dcmik_model* model, const double pose[7], const double* start, double* q_out,
                          double* achieved7, double* pos_err_m, double* rot_err_rad);

/* Frees the model (NULL: nothing). */
void dcmik_model_close(dcmik_model* model);

/* ---- the solves on raw arrays (dcmik_cli.kernels.fastkin.SolveArgs mirrors the struct) ------------------- */

/* The arguments of the solves, one struct (fastkin.py's SolveArgs mirrors it field for field, in this
 * order): the chain, the targets (W = 9: nine-vectors; 3 or 7: metres and quaternions), the starts, the
 * settings' arrays, the outputs; `turns`, `c` the metres solves' only, `first`, `threads` the nine-vector
 * solves', `net`, `dims` lm's (the model's 13 addresses and [B, C, w, float32 (1) or 0]), `keys` the nine-vector
 * solves' (optional; added last: a program built against an older header is rebuilt). Zero the struct first
 * (`DcmikSolveArgs a = {0};`): a field added at its end then stays NULL. */
typedef struct DcmikSolveArgs {
  const double* chain;   /* (dof + 1, 16) the serial chain (fastkin.cpp's header comment) */
  int64_t dof;
  const double* targets; /* (N, W) */
  int64_t N;
  int64_t W;
  const double* b;       /* (R, dof) starts, R = 1 (one for all) or N */
  int64_t R;
  const double* lo;      /* (dof,) joint limits */
  const double* hi;
  const bool* free;      /* (dof,) false: the joint keeps its start value */
  const double* weights; /* (9,) the error rows' weights */
  const double* gains;   /* (9,) feedback gains */
  const double* f;       /* (6,) fparams: damping, pos_tol, rot_tol, stall gain, stall rel, position_only;
                            gradient (9,): then eta, momentum, step_cap (damping: the metric's epsilon) */
  const int64_t* n;      /* (11,) iparams: lazy, -, starts, iterations, patience, stall_after, seed, stream, -,
                            pad_limit, jacobian_every (lm); gradient (14,): then metric_every, feedback (1),
                            inner_steps (1) */
  const bool* turns;     /* (dof,) whole turns moved to the equivalent nearest the start (metres solves) */
  const double* c;       /* (5,) checks: scale, max coordinate, reach (arm lengths), start slack, half-turn w */
  int64_t first;         /* the first target's index (its random stream; nine-vector solves) */
  int64_t threads;       /* >= 1 (nine-vector solves) */
  double* fb;            /* float64 out: N * (dof + 11) [q | pose9 | pos_err | rot_err], metres solves
                            N * (dof + 27): then [xyzquat (N, 7) | targets9 (N, 9)] */
  int64_t* nb;           /* int64 out: N * 5 [iterations | restart | queries | converged | stalled] */
  double* tb;            /* float64 out: tlen * (N + 1) [curve (tlen) | trace (tlen, N)] */
  int64_t tlen;          /* iterations + 1, at most pad_limit */
  const void* const* net;/* lm: 13 addresses [W1, b1, P1, V1, W2, b2, P2, V2, Wo, bo, in_mean, in_std, out_std],
                            V1 and V2 NULL for the LSTM */
  const int64_t* dims;   /* lm: [B, C, w, float32 (1) or float64 (0)] */
  const uint64_t* keys;  /* nine-vector solves: (N,) each target's key of its restarts' random stream in place
                            of its index `first` + i (a target keyed by itself draws the same restarts in any
                            batch); NULL (as a zeroed struct has it): the index */
} DcmikSolveArgs;

/* Each returns 0, 1 where a check refuses (metres solves only), 2 on arguments it cannot take. */
int64_t dcmik_exact_solve_metres(const DcmikSolveArgs* a);
int64_t dcmik_exact_solve_nine(const DcmikSolveArgs* a);
int64_t dcmik_lm_solve_metres(const DcmikSolveArgs* a);
int64_t dcmik_lm_solve_nine(const DcmikSolveArgs* a);
/* dcmik_lm_solve_nine's arguments and outputs with the gradient method's step (solvers/gradient.py: the
 * model's Jacobian-transpose gradient of the metric loss, momentum, the step cap, feedback); only with
 * feedback and one inner step (n[12] = n[13] = 1; 2 otherwise) */
int64_t dcmik_gradient_solve_nine(const DcmikSolveArgs* a);

/* pose (B, 9) and, where J is not NULL, the geometric Jacobian J (B, 9, dof) of q (B, dof) */
void dcmik_fk_jac(const double* chain, int64_t dof, const double* q, int64_t B, double* pose, double* J);
/* out (N, 7) metres and x, y, z, w quaternions of 9-vector poses (N, 9) */
void dcmik_pose_to_xyzquat(const double* pose, int64_t N, double scale, double half_turn_w, double* out);

#ifdef __cplusplus
}
#endif

#endif /* DCMIK_H */
