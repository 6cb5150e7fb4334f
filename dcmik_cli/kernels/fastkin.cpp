// Serial-chain kinematics and the exact solver's whole loop, for dcmik_cli/fastkin.py.
//
// The contract is the pure-torch code's: `fk` and `fk_jac` give what Arm.forward_kinematics and
// Arm.jacobian give (arms/urdf.py, arms/chain.py; tested against them, PyBullet and finite
// differences), and `exact_solve` runs what solvers/loop.py runs with solvers/damped.py's exact step
// (the same rows, starts, random streams, freezing, restarts, stall stop and answers; tested against
// it). What this file adds is speed: a row's kinematics is a few dozen flops on 3 x 3 matrices, which
// torch spends hundreds of dispatched operators on. `lm_solve` is the same loop with lm's step, the
// Jacobian a gated model's (GatedNet: model.py's forward-mode Jacobian, one row at a time, with the
// step kernels of gated_kernels.h, fastcell.cpp's; tested against it and finite differences via `net_jacobian`).
// The plain library's `dcmik_gradient_solve_nine` is the loop with solvers/gradient.py's step (feedback, one
// inner step): its answers are the torch loop's to rounding (tests/test_plain_gradient.py).
//
// An arm is a chain tensor (dof + 1, 16) float64: row i < dof is movable joint i, [R (9, row-major) |
// t (3)] the constant transform from the previous joint's moving frame, [12:15] its axis in its own
// frame, [15] 1 for a prismatic joint (moves by q times the axis), 0 for a revolute one (turns by q
// about the axis); row dof is the fixed tail to the end effector [R | t] and [12] the arm length.
// Poses are dcmik's 9-vector [p / scale | z axis | x axis]; J (9, dof) its geometric Jacobian.
//
// Built twice (fastkin.py): as the torch extension (the tensor ops at the end, registered with torch), and
// with -DDCMIK_PLAIN as a plain shared library without torch's headers (the end left out, rows on
// std::threads instead of torch's): the `extern "C"` functions of dcmik.h, the exact and lm solves, the
// kinematics and the pose conversion on plain buffers, which a process that never imports torch calls
// through ctypes (start-up) and a C program links against (with dcmik_model.cpp's model files). The same
// source and the same flags: the same answers, to the bit (tests/test_fastkin.py, tests/test_plain_lm.py).
#ifndef DCMIK_PLAIN
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>
#endif

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <memory>
#include <thread>
#include <vector>

#include "dcmik.h"           // DcmikSolveArgs and the C entry points' declarations
#include "gated_kernels.h"  // the gated cells' step kernels (GatedNet's, fastcell.cpp's too)

namespace {

constexpr int64_t W = 16;  // chain row width
constexpr double INF = std::numeric_limits<double>::infinity();

inline void matmul3(const double* a, const double* b, double* out) {
  double r[9];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) r[3 * i + j] = a[3 * i] * b[j] + a[3 * i + 1] * b[3 + j] + a[3 * i + 2] * b[6 + j];
  for (int k = 0; k < 9; ++k) out[k] = r[k];
}

inline void matvec3(const double* a, const double* v, double* out) {
  double r[3];
  for (int i = 0; i < 3; ++i) r[i] = a[3 * i] * v[0] + a[3 * i + 1] * v[1] + a[3 * i + 2] * v[2];
  out[0] = r[0], out[1] = r[1], out[2] = r[2];
}

inline void cross(const double* a, const double* b, double* out) {
  out[0] = a[1] * b[2] - a[2] * b[1];
  out[1] = a[2] * b[0] - a[0] * b[2];
  out[2] = a[0] * b[1] - a[1] * b[0];
}

// The pose (9) of one row and, where J is not null, its Jacobian (9, dof) row-major. Never cloned for a
// constant argument (a call with J null): a clone's code may round otherwise, and every caller's pose must
// be the same bits (solve_targets' answers: the pose measured in the loop and the winner's)
__attribute__((noclone)) void kin_row(const double* chain, int64_t dof, const double* q, double* pose, double* J) {
  double R[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1}, p[3] = {0, 0, 0};
  // world axes and points on them, kept for the Jacobian (dof <= MAX_JOINTS: on the heap past 64)
  double small[2 * 3 * 64];
  std::vector<double> big;
  double* omega = small;
  if (J && dof > 64) {
    big.resize(6 * dof);
    omega = big.data();
  }
  double* origin = omega + 3 * dof;
  for (int64_t i = 0; i < dof; ++i) {
    const double* c = chain + W * i;
    const double t[3] = {c[9], c[10], c[11]};
    double d[3];
    matvec3(R, t, d);
    p[0] += d[0], p[1] += d[1], p[2] += d[2];
    matmul3(R, c, R);
    const double* ax = c + 12;
    double w[3];
    matvec3(R, ax, w);
    if (c[15] != 0.0) {
      p[0] += q[i] * w[0], p[1] += q[i] * w[1], p[2] += q[i] * w[2];
    } else {
      // R · Rot(ax, θ) = R + sin θ · R K + (1 − cos θ) · R K², K the axis' cross-product matrix
      const double s = std::sin(q[i]), v = 1.0 - std::cos(q[i]);
      const double x = ax[0], y = ax[1], z = ax[2];
      const double K[9] = {0, -z, y, z, 0, -x, -y, x, 0};
      double RK[9], RKK[9];
      matmul3(R, K, RK);
      matmul3(RK, K, RKK);
      for (int k = 0; k < 9; ++k) R[k] += s * RK[k] + v * RKK[k];
    }
    if (J) {
      omega[3 * i] = w[0], omega[3 * i + 1] = w[1], omega[3 * i + 2] = w[2];
      origin[3 * i] = p[0], origin[3 * i + 1] = p[1], origin[3 * i + 2] = p[2];
    }
  }
  const double* tail = chain + W * dof;
  const double scale = tail[12];
  {
    const double t[3] = {tail[9], tail[10], tail[11]};
    double d[3];
    matvec3(R, t, d);
    p[0] += d[0], p[1] += d[1], p[2] += d[2];
    matmul3(R, tail, R);
  }
  const double zx[3] = {R[2], R[5], R[8]}, xx[3] = {R[0], R[3], R[6]};
  pose[0] = p[0] / scale, pose[1] = p[1] / scale, pose[2] = p[2] / scale;
  pose[3] = zx[0], pose[4] = zx[1], pose[5] = zx[2];
  pose[6] = xx[0], pose[7] = xx[1], pose[8] = xx[2];
  if (!J) return;
  for (int64_t i = 0; i < dof; ++i) {
    const double* w = omega + 3 * i;
    double dp[3], dz[3], dx[3];
    if (chain[W * i + 15] != 0.0) {
      dp[0] = w[0] / scale, dp[1] = w[1] / scale, dp[2] = w[2] / scale;
      dz[0] = dz[1] = dz[2] = dx[0] = dx[1] = dx[2] = 0.0;
    } else {
      const double r[3] = {p[0] - origin[3 * i], p[1] - origin[3 * i + 1], p[2] - origin[3 * i + 2]};
      cross(w, r, dp);
      dp[0] /= scale, dp[1] /= scale, dp[2] /= scale;
      cross(w, zx, dz);
      cross(w, xx, dx);
    }
    for (int k = 0; k < 3; ++k) {
      J[k * dof + i] = dp[k];
      J[(3 + k) * dof + i] = dz[k];
      J[(6 + k) * dof + i] = dx[k];
    }
  }
}

// `f(i0, i1)` over [0, N) in chunks: torch's threads (the extension), or `threads` std::threads (the
// plain library); each row is independent of the others, so the chunks do not change any answer
template <typename F>
void parallel_rows(int64_t N, int64_t grain, int64_t threads, const F& f) {
#ifndef DCMIK_PLAIN
  (void)threads;
  at::parallel_for(0, N, grain, f);
#else
  const int64_t n = std::max<int64_t>(1, std::min(threads, (N + grain - 1) / std::max<int64_t>(grain, 1)));
  if (n <= 1) {
    if (N > 0) f(0, N);
    return;
  }
  std::vector<std::thread> pool;
  for (int64_t t = 0; t < n; ++t) pool.emplace_back([&f, N, n, t] { f(N * t / n, N * (t + 1) / n); });
  for (std::thread& th : pool) th.join();
#endif
}


// --- the exact solve ---------------------------------------------------------------------------
// Solves A x = b (n x n, row-major, overwritten) by Gaussian elimination with partial pivoting, as
// torch.linalg.solve's LU does; a zero pivot leaves non-finite values, which the caller zeroes.
void lu_solve(double* A, double* b, int n) {
  for (int k = 0; k < n; ++k) {
    int piv = k;
    double best = std::fabs(A[k * n + k]);
    for (int i = k + 1; i < n; ++i)
      if (std::fabs(A[i * n + k]) > best) best = std::fabs(A[i * n + k]), piv = i;
    if (piv != k) {
      for (int j = 0; j < n; ++j) std::swap(A[k * n + j], A[piv * n + j]);
      std::swap(b[k], b[piv]);
    }
    const double d = A[k * n + k];
    for (int i = k + 1; i < n; ++i) {
      const double f = A[i * n + k] / d;
      if (f == 0.0) continue;
      for (int j = k + 1; j < n; ++j) A[i * n + j] -= f * A[k * n + j];
      b[i] -= f * b[k];
    }
  }
  for (int k = n - 1; k >= 0; --k) {
    double s = b[k];
    for (int j = k + 1; j < n; ++j) s -= A[k * n + j] * b[j];
    b[k] = s / A[k * n + k];
  }
}

// solvers/ops.py damped_step for one row: Δ = (Jᵀ W J + λ I)⁻¹ Jᵀ W e over the joints with use[j],
// or Jᵀ (J Jᵀ + λ I)⁻¹ e for more than nine joint values; non-finite values come back as 0.
void damped_step(const double* J, const double* e, const double* sw, double lam, const char* use, int64_t dof,
                 double* delta, std::vector<double>& scratch) {
  scratch.resize(9 * dof + 81 + 9 + (dof <= 9 ? dof * dof : 0));
  double* Jw = scratch.data();  // (9, dof)
  for (int k = 0; k < 9; ++k)
    for (int64_t j = 0; j < dof; ++j) Jw[k * dof + j] = use[j] ? J[k * dof + j] * sw[k] : 0.0;
  double ew[9];
  for (int k = 0; k < 9; ++k) ew[k] = e[k] * sw[k];
  if (dof <= 9) {
    const int n = static_cast<int>(dof);
    double* A = Jw + 9 * dof;
    for (int i = 0; i < n; ++i)
      for (int j = 0; j < n; ++j) {
        double s = 0.0;
        for (int k = 0; k < 9; ++k) s += Jw[k * dof + i] * Jw[k * dof + j];
        A[i * n + j] = s + (i == j ? lam : 0.0);
      }
    for (int i = 0; i < n; ++i) {
      double s = 0.0;
      for (int k = 0; k < 9; ++k) s += Jw[k * dof + i] * ew[k];
      delta[i] = s;
    }
    lu_solve(A, delta, n);
  } else {
    double* A = Jw + 9 * dof;
    for (int i = 0; i < 9; ++i)
      for (int j = 0; j < 9; ++j) {
        double s = 0.0;
        for (int64_t c = 0; c < dof; ++c) s += Jw[i * dof + c] * Jw[j * dof + c];
        A[i * 9 + j] = s + (i == j ? lam : 0.0);
      }
    lu_solve(A, ew, 9);
    for (int64_t c = 0; c < dof; ++c) {
      double s = 0.0;
      for (int k = 0; k < 9; ++k) s += Jw[k * dof + c] * ew[k];
      delta[c] = s;
    }
  }
  for (int64_t j = 0; j < dof; ++j)
    if (!std::isfinite(delta[j])) delta[j] = 0.0;
}

// kinematics.pose_to_rotation: the rotation (row-major) rebuilt from a 9-vector's axes, z first
void pose_rotation(const double* pose, double* R) {
  double z[3] = {pose[3], pose[4], pose[5]}, x[3] = {pose[6], pose[7], pose[8]};
  // torch.nn.functional.normalize: x / max(|x|, 1e-12)
  double nz = std::max(std::sqrt(z[0] * z[0] + z[1] * z[1] + z[2] * z[2]), 1e-12);
  for (double& v : z) v /= nz;
  const double d = x[0] * z[0] + x[1] * z[1] + x[2] * z[2];
  for (int k = 0; k < 3; ++k) x[k] -= d * z[k];
  double nx = std::max(std::sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2]), 1e-12);
  for (double& v : x) v /= nx;
  double y[3];
  cross(z, x, y);
  for (int k = 0; k < 3; ++k) R[3 * k] = x[k], R[3 * k + 1] = y[k], R[3 * k + 2] = z[k];
}

struct Settings {
  double damping, pos_tol, rot_tol, stall_gain, stall_rel;
  bool position_only, lazy;
  int64_t N, starts, T, patience, stall_after, seed, stream, first_target, pad_limit;
  const double *w, *sw, *gain, *lower, *upper;
  const bool* free;
  // lm: a fresh Jacobian every `jacobian_every` accepted steps, Broyden between (damped.py's
  // update_jacobian); the start pool (loop.py's start_pool): `keep` ranked joint vectors per target
  // (N, keep, dof), restart k's a-th beginning from member k - `pool_offset` + (starts - 1) a
  int64_t jacobian_every = 1;
  const double* pool = nullptr;
  int64_t keep = 0, pool_offset = 0;
  // gradient (solvers/gradient.py with feedback and one inner step): the step η, the momentum μ, the cap
  // on a joint's move (a share of its range), the metric's refresh period (0: the plain loss, taken at the
  // start) and its ε (`damping`)
  bool gradient = false;
  double eta = 0.0, momentum = 0.0, step_cap = 0.0;
  int64_t metric_every = 0;
  // the targets' own keys of their restart streams (N,) in place of first_target + index (loop.py's
  // target_keys: a target draws the same restarts in any batch); null: the index keys
  const uint64_t* keys = nullptr;
};

constexpr double LAMBDA_MIN = 1e-9, LAMBDA_MAX = 1e6, LAMBDA_DOWN = 1.0 / 3.0, LAMBDA_UP = 10.0;

// loop.py's counter_uniform: splitmix64's finaliser over a row's keys, one draw per column
inline uint64_t mix(uint64_t x) {
  x += 0x9E3779B97F4A7C15ULL;
  x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ULL;
  x = (x ^ (x >> 27)) * 0x94D049BB133111EBULL;
  return x ^ (x >> 31);
}

// A gated model for GatedNet: the addresses of [W1, b1, P1, V1, W2, b2, P2, V2, Wo, bo, in_mean, in_std,
// out_std] (model.py's layout; V null for the LSTM), B blocks of C cells, step width w, float32 or float64
struct NetSpec {
  const void* p[13];
  int64_t B, C, w;
  bool f32;
};

// lm's linearisation: a gated PoseModel's Jacobian at one joint vector (model.py's `jacobian` in
// forward mode: fused.py's gated_forward and gated_tangents with one row), in the model's dtype T,
// returned as float64 with non-finite entries zeroed (solvers/ops.py's `jacobian`). Plain loops over
// the model's weights instead of torch operators: a row costs its flops, not hundreds of dispatches.
struct Linearisation {
  virtual ~Linearisation() = default;
  virtual void jacobian(const double* q, double* J) = 0;  // q (dof,), J (9, dof) row-major
};

template <typename T>
struct GatedNet : Linearisation {
  int64_t w, B, C, H, G, steps, D;
  const T *W1, *b1, *P1, *V1, *W2, *b2, *P2, *V2, *Wo, *in_mean, *in_std, *out_std;
  std::vector<T> Z[2], CS[2], TAU[2], HB[2], a, u, x1, inv, da, dz[2][2], dh[2], zr, csr, taur, dzr;
  // arms of at most L joint values: direction j in lane j of lane-major buffers (da8 (L, G), dz8 (L, (C+3)·B),
  // dh8 (L, H)), each lane's units contiguous, so the tangent steps are vector operations over units
  // (tangent_lanes) and the products store whole vectors (matT_lanes)
  static constexpr int64_t L = 8;
  std::vector<T> da8, dz8[2][2], dh8[2];

  GatedNet(const NetSpec& net, int64_t dof) {
    auto p = [&](int i) -> const T* { return static_cast<const T*>(net.p[i]); };
    W1 = p(0), b1 = p(1), P1 = p(2), V1 = p(3), W2 = p(4), b2 = p(5), P2 = p(6), V2 = p(7), Wo = p(8);
    in_mean = p(10), in_std = p(11), out_std = p(12);
    B = net.B, C = net.C, H = B * C, G = 3 * B + H, w = net.w;
    steps = dof / w, D = dof;
    for (int l = 0; l < 2; ++l) {
      Z[l].resize(steps * (C + 3) * B), CS[l].resize(steps * 2 * C * B), TAU[l].resize(steps * C * B);
      HB[l].resize(steps * H), dh[l].resize(H * D);
      dz[l][0].resize((C + 3) * B * D), dz[l][1].resize((C + 3) * B * D);
    }
    a.resize(G), u.resize(D), x1.resize(w + H), inv.resize(w), da.resize(G * D);
    if (D <= L) {
      da8.resize(G * L);
      for (int l = 0; l < 2; ++l) dh8[l].resize(H * L), dz8[l][0].resize((C + 3) * B * L), dz8[l][1].resize((C + 3) * B * L);
    }
    zr.resize((C + 3) * B * D), csr.resize(2 * C * B * D), taur.resize(C * B * D), dzr.resize((C + 3) * B * D);
    for (int64_t k = 0; k < w; ++k) inv[k] = T(1) / in_std[k];
    W1p = pack(W1, w + H), W2p = pack(W2, H);
  }

  // fastcell.cpp's add_links_of_prev at the units b .. b + |X| of every block row: ι and φ gain s_{t-1}
  // through the peepholes and, with links, the three gates of t-1; ω gains ω_{t-1}. `prev` ((C+3)·B) is
  // the previous step's z, or its tangent: the forward pass adds to the preactivations, the tangent pass
  // to their tangents
  template <typename X>
  void add_links(int64_t b, const T* __restrict prev, const T* __restrict P, const T* __restrict V, X& ai, X& af,
                 X& ao) const {
    for (int64_t c = 0; c < C; ++c) {
      const X sp = ldx<X>(prev + c * B + b);
      ai += ldx<X>(P + c * B + b) * sp, af += ldx<X>(P + (C + c) * B + b) * sp;
    }
    if (!V) return;
    for (int64_t j = 0; j < 3; ++j) {
      const X g = ldx<X>(prev + (C + j) * B + b);
      ai += ldx<X>(V + j * B + b) * g, af += ldx<X>(V + (3 + j) * B + b) * g;
    }
    ao += ldx<X>(V + 8 * B + b) * ldx<X>(prev + (C + 2) * B + b);
  }

  // fastcell.cpp's links_prev and cell_state for one row at the units b .. b + |X| of every block row
  template <typename X>
  void links_units(int64_t b, T* __restrict a, const T* __restrict zp, const T* __restrict P,
                   const T* __restrict V) const {
    X ai = ldx<X>(a + b), af = ldx<X>(a + B + b), ao = ldx<X>(a + 2 * B + b);
    add_links<X>(b, zp, P, V, ai, af, ao);
    stx<X>(a + b, ai), stx<X>(a + B + b, af), stx<X>(a + 2 * B + b, ao);
  }
  template <typename X>
  void cell_units(int64_t b, T* __restrict a, T* __restrict z, T* __restrict cs, const T* __restrict zp,
                  const T* __restrict P, const T* __restrict V) const {
    const X gi = ldx<X>(z + C * B + b), gf = ldx<X>(z + (C + 1) * B + b);
    X ao = ldx<X>(a + 2 * B + b);
    for (int64_t c = 0; c < C; ++c) {
      const X sp = zp ? ldx<X>(zp + c * B + b) : X{};
      const X s = zp ? gi * ldx<X>(cs + c * B + b) + gf * sp : gi * ldx<X>(cs + c * B + b);
      stx<X>(cs + (C + c) * B + b, sp), stx<X>(z + c * B + b, s);
      ao += ldx<X>(P + (2 * C + c) * B + b) * s;
    }
    if (V) ao += ldx<X>(V + 6 * B + b) * gi + ldx<X>(V + 7 * B + b) * gf;
    stx<X>(a + 2 * B + b, ao);
  }

  // one gated step (fastcell.cpp's step_rows with N = 1, the elementwise work in vectors over the units:
  // the scalar exp per gate had been a third of a row's Jacobian, step_rows' loops over one row a sixth):
  // a (G) the preactivations, in place
  __attribute__((noinline)) void step(T* a_, const T* zp, T* z, T* cs, T* tau, T* h, const T* P, const T* V) const {
    int64_t b = 0;
    if (zp) {
      for (; b + NV <= B; b += NV) links_units<vec>(b, a_, zp, P, V);
      for (; b < B; ++b) links_units<T>(b, a_, zp, P, V);
    }
    activate<T>(a_, z + C * B, 2 * B, true);  // ι, φ
    activate<T>(a_ + 3 * B, cs, C * B, false);  // cell inputs
    for (b = 0; b + NV <= B; b += NV) cell_units<vec>(b, a_, z, cs, zp, P, V);
    for (; b < B; ++b) cell_units<T>(b, a_, z, cs, zp, P, V);
    activate<T>(a_ + 2 * B, z + (C + 2) * B, B, true);  // ω
    activate<T>(z, tau, C * B, false);
    for (int64_t c = 0; c < C; ++c) {
      for (b = 0; b + NV <= B; b += NV)
        stx<vec>(h + c * B + b, ldx<vec>(z + (C + 2) * B + b) * ldx<vec>(tau + c * B + b));
      for (; b < B; ++b) h[c * B + b] = z[(C + 2) * B + b] * tau[c * B + b];
    }
  }

  // out (G, A) = Wᵀ x for x (K, A), W (K, G) row-major: register tiles of V vectors of outputs by J
  // directions, so each load of W feeds J multiply-adds and V·J independent sums hide the FMA latency
  // (a matrix-vector loop would store every partial sum)
  template <int V, int J>
  int64_t tiles(const T* __restrict W, const T* __restrict x, int64_t K, int64_t A, T* __restrict out,
                int64_t g0) const {
    constexpr int L = 32 / sizeof(T), M = V * L;
    for (; g0 + M <= G; g0 += M)
      for (int64_t j0 = 0; j0 < A; j0 += J) {
        const int64_t nj = std::min<int64_t>(J, A - j0);
        T acc[J][M] = {};
        for (int64_t k = 0; k < K; ++k) {
          const T* __restrict r = W + k * G + g0;
          T c[J];
#pragma GCC unroll 8
          for (int jj = 0; jj < J; ++jj) c[jj] = jj < nj ? x[k * A + j0 + jj] : T(0);
#pragma GCC unroll 8
          for (int jj = 0; jj < J; ++jj)
#pragma GCC unroll 64
            for (int l = 0; l < M; ++l) acc[jj][l] += r[l] * c[jj];
        }
        for (int jj = 0; jj < nj; ++jj)
          for (int l = 0; l < M; ++l) out[(g0 + l) * A + j0 + jj] = acc[jj][l];
      }
    return g0;
  }

  void matT(const T* __restrict W, const T* __restrict x, int64_t K, int64_t A, T* __restrict out) const {
    int64_t g0 = A == 1 ? tiles<4, 1>(W, x, K, A, out, 0) : tiles<2, 4>(W, x, K, A, out, 0);
    g0 = tiles<1, 4>(W, x, K, A, out, g0);
    for (; g0 < G; ++g0)
      for (int64_t j = 0; j < A; ++j) {
        T acc = T(0);
        for (int64_t k = 0; k < K; ++k) acc += W[k * G + g0] * x[k * A + j];
        out[g0 * A + j] = acc;
      }
  }

  typedef T vec __attribute__((vector_size(32), aligned(sizeof(T)), __may_alias__));
  static constexpr int NV = 32 / sizeof(T), PW = 3 * NV;

  // A weight matrix W (K, G) row-major, packed for the products below: tile i (outputs i·PW .. i·PW + PW)
  // is K rows of PW contiguous values, so a tile's loads run through memory in order (down W's column
  // strip, a row of W apart, they stalled on the cache); the outputs past the last whole tile stay in W
  struct Packed {
    std::vector<T> p;
    const T* W;
    int64_t K, tiles;
  };
  Packed pack(const T* W, int64_t K) const {
    Packed P{std::vector<T>(G / PW * K * PW), W, K, G / PW};
    for (int64_t i = 0; i < P.tiles; ++i)
      for (int64_t k = 0; k < K; ++k)
        for (int64_t l = 0; l < PW; ++l) P.p[(i * K + k) * PW + l] = W[k * G + i * PW + l];
    return P;
  }
  Packed W1p, W2p;

  // out (G) = Wᵀ x over W's rows k0 .. k0 + K, the forward pass's product: S tiles at once (3·S independent
  // sums hide the multiply-add latency) from tile i0; returns the tile where it ended
  template <int S>
  int64_t vec_tiles(const Packed& P, int64_t k0, int64_t K, const T* __restrict x, T* __restrict out, int64_t i0) const {
    for (; i0 + S <= P.tiles; i0 += S) {
      vec acc[3 * S] = {};
      for (int64_t k = 0; k < K; ++k) {
        const T c = x[k];
#pragma GCC unroll 4
        for (int s = 0; s < S; ++s) {
          const T* __restrict r = P.p.data() + ((i0 + s) * P.K + k0 + k) * PW;
#pragma GCC unroll 3
          for (int v = 0; v < 3; ++v) acc[3 * s + v] += *reinterpret_cast<const vec*>(r + v * NV) * c;
        }
      }
      for (int v = 0; v < 3 * S; ++v) *reinterpret_cast<vec*>(out + i0 * PW + v * NV) = acc[v];
    }
    return i0;
  }

  __attribute__((noinline)) void matvec(const Packed& P, int64_t k0, int64_t K, const T* __restrict x,
                                         T* __restrict out) const {
    int64_t i0 = vec_tiles<3>(P, k0, K, x, out, 0);
    vec_tiles<1>(P, k0, K, x, out, i0);
    for (int64_t g = P.tiles * PW; g < G; ++g) {
      T acc = T(0);
      for (int64_t k = 0; k < K; ++k) acc += P.W[(k0 + k) * G + g] * x[k];
      out[g] = acc;
    }
  }

  // lanes j0 .. j0+J of out (L, G) = (W over its rows k0 .. k0 + K)ᵀ x for x (L, K) at lane stride xs: S tiles
  // by the J lanes at once, so each load of W feeds J multiply-adds and 3·S·J independent sums hide their
  // latency, from tile i0; returns the tile where it ended
  template <int S, int J>
  int64_t lane_tiles(const Packed& P, int64_t k0, int64_t K, const T* __restrict x, int64_t xs, T* __restrict out,
                     int64_t i0, int j0) const {
    for (; i0 + S <= P.tiles; i0 += S) {
      vec acc[3 * S][J] = {};
      for (int64_t k = 0; k < K; ++k) {
        T c[J];
#pragma GCC unroll 4
        for (int jj = 0; jj < J; ++jj) c[jj] = x[(j0 + jj) * xs + k];
#pragma GCC unroll 4
        for (int s = 0; s < S; ++s) {
          const T* __restrict r = P.p.data() + ((i0 + s) * P.K + k0 + k) * PW;
#pragma GCC unroll 3
          for (int v = 0; v < 3; ++v) {
            const vec wv = *reinterpret_cast<const vec*>(r + v * NV);
#pragma GCC unroll 4
            for (int jj = 0; jj < J; ++jj) acc[3 * s + v][jj] += wv * c[jj];
          }
        }
      }
      for (int v = 0; v < 3 * S; ++v)
        for (int jj = 0; jj < J; ++jj) *reinterpret_cast<vec*>(out + (j0 + jj) * G + i0 * PW + v * NV) = acc[v][jj];
    }
    return i0;
  }

  template <int S, int J>
  void lane_block(const Packed& P, int64_t k0, int64_t K, const T* __restrict x, int64_t xs, T* __restrict out,
                  int j0) const {
    const int64_t i0 = lane_tiles<S, J>(P, k0, K, x, xs, out, 0, j0);
    if (S > 1) lane_tiles<1, J>(P, k0, K, x, xs, out, i0, j0);
    for (int64_t g = P.tiles * PW; g < G; ++g)
      for (int jj = 0; jj < J; ++jj) {
        T acc = T(0);
        for (int64_t k = 0; k < K; ++k) acc += P.W[(k0 + k) * G + g] * x[(j0 + jj) * xs + k];
        out[(j0 + jj) * G + g] = acc;
      }
  }

  // the first `active` lanes of out (L, G) = (W over its rows k0 .. k0 + K)ᵀ x, x (L, K) at lane stride xs: the
  // lanes' tangents (the directions that have entered; the others are never read), written out explicitly
  // and out of line, so that the code does not hang on the compiler's inlining choices. In blocks of 3 lanes
  // by one tile or 2 lanes by two (blocks of 4 by one need 17 vector registers of AVX2's 16: a spilled sum
  // held every iteration up)
  __attribute__((noinline)) void matT_lanes(const Packed& P, int64_t k0, int64_t K, const T* __restrict x, int64_t xs,
                                             T* __restrict out, int64_t active) const {
    for (int j0 = 0; j0 < active;) {
      const int64_t r = active - j0;
      if (r >= 3 && r != 4) lane_block<1, 3>(P, k0, K, x, xs, out, j0), j0 += 3;
      else if (r >= 2) lane_block<2, 2>(P, k0, K, x, xs, out, j0), j0 += 2;
      else lane_block<2, 1>(P, k0, K, x, xs, out, j0), j0 += 1;
    }
  }

  // layer l's tangent step t for the A directions in `da` (the first Ap carried in dzp (C+3, B, Ap)):
  // fastcell's tangent_block with the directions as its batch axis (one call per block, not per block
  // and direction), so the step's states are laid out once per direction and dzp's fresh columns are 0
  void tangent(int l, int64_t t, int64_t A, int64_t Ap, const T* dzp, T* dz_out, T* dh_out, const T* P, const T* V) {
    const int64_t zs = (C + 3) * B, cs = 2 * C * B, ts = C * B;
    auto spread = [&](const T* src, int64_t rows, T* dst) {
      for (int64_t r = 0; r < rows; ++r)
        for (int64_t j = 0; j < A; ++j) dst[r * A + j] = src[r];
    };
    spread(&Z[l][t * zs], zs, zr.data());
    spread(&CS[l][t * cs], cs, csr.data());
    spread(&TAU[l][t * ts], ts, taur.data());
    if (t)
      for (int64_t r = 0; r < zs; ++r)
        for (int64_t j = 0; j < A; ++j) dzr[r * A + j] = j < Ap ? dzp[r * Ap + j] : T(0);
    for (int64_t b = 0; b < B; ++b)
      tangent_block<T>(da.data(), t ? dzr.data() : nullptr, zr.data(), csr.data(), taur.data(), P, V, dz_out, dh_out, B,
                       C, 1, t ? 1 : 0, A, b, 0);
  }

  // X: a vector of NV units or one unit (T), for tangent_units
  template <typename X>
  static X ldx(const T* p) {
    if constexpr (sizeof(X) == sizeof(T)) return *p;
    else return *reinterpret_cast<const X*>(p);
  }
  template <typename X>
  static void stx(T* p, X v) {
    if constexpr (sizeof(X) == sizeof(T)) *p = v;
    else *reinterpret_cast<X*>(p) = v;
  }

  // tangent_block's equations for one direction at the units b .. b + |X| of every block row: d (G) that
  // direction's preactivation tangents, dzp ((C+3)·B) its z tangents at the previous step (null where
  // there are none: the first step, or the direction enters now); dz ((C+3)·B) and dh (H) out
  template <typename X>
  void tangent_units(int64_t b, const T* __restrict Zt, const T* __restrict CSt, const T* __restrict TAUt,
                     const T* __restrict d, const T* __restrict dzp, T* __restrict dz, T* __restrict dh,
                     const T* __restrict P, const T* __restrict V) const {
    const X zi = ldx<X>(Zt + C * B + b), zf = ldx<X>(Zt + (C + 1) * B + b), zo = ldx<X>(Zt + (C + 2) * B + b);
    X di = ldx<X>(d + b), df = ldx<X>(d + B + b), dom = ldx<X>(d + 2 * B + b);
    if (dzp) add_links<X>(b, dzp, P, V, di, df, dom);
    di *= zi * (T(1) - zi), df *= zf * (T(1) - zf);
    for (int64_t c = 0; c < C; ++c) {
      const X cn = ldx<X>(CSt + c * B + b), gain = zi * (T(1) - cn * cn);
      // φ's tangent reaches s through s_{t-1} (0 at the first step) also for a direction that enters now
      X v = ldx<X>(d + (3 + c) * B + b) * gain + di * cn + df * ldx<X>(CSt + (C + c) * B + b);
      if (dzp) v += zf * ldx<X>(dzp + c * B + b);
      stx<X>(dz + c * B + b, v);
      dom += ldx<X>(P + (2 * C + c) * B + b) * v;
    }
    if (V) dom += ldx<X>(V + 6 * B + b) * di + ldx<X>(V + 7 * B + b) * df;
    dom *= zo * (T(1) - zo);
    stx<X>(dz + C * B + b, di), stx<X>(dz + (C + 1) * B + b, df), stx<X>(dz + (C + 2) * B + b, dom);
    for (int64_t c = 0; c < C; ++c) {
      const X tau = ldx<X>(TAUt + c * B + b);
      stx<X>(dh + c * B + b, dom * tau + zo * (T(1) - tau * tau) * ldx<X>(dz + c * B + b));
    }
  }

  // layer l's tangent step t for the first `now` directions of da8, the first `carried` of them carried
  // in dzp from the previous step (the others enter now): dz (L, (C+3)·B) and dh (L, H) out. Vectors run
  // over a direction's units (its state's layout), so only the directions that have entered cost work
  __attribute__((noinline)) void tangent_lanes(int l, int64_t t, int64_t now, int64_t carried, const T* __restrict dzp,
                                                T* __restrict dz, T* __restrict dh, const T* P, const T* V) const {
    const int64_t zs = (C + 3) * B;
    const T* Zt = &Z[l][t * zs];
    const T* CSt = &CS[l][t * 2 * C * B];
    const T* TAUt = &TAU[l][t * C * B];
    for (int64_t j = 0; j < now; ++j) {
      const T* d = da8.data() + j * G;
      const T* p = j < carried ? dzp + j * zs : nullptr;
      T *z = dz + j * zs, *h = dh + j * H;
      int64_t b = 0;
      for (; b + NV <= B; b += NV) tangent_units<vec>(b, Zt, CSt, TAUt, d, p, z, h, P, V);
      for (; b < B; ++b) tangent_units<T>(b, Zt, CSt, TAUt, d, p, z, h, P, V);
    }
  }

  // the tangents of an arm of at most L joint values, direction j in lane j (after the forward pass)
  __attribute__((noinline)) void tangents_in_lanes(double* J) {
    int cur = 0;
    for (int64_t t = 0; t < steps; ++t) {
      const int64_t carried = t * w, now = (t + 1) * w;
      if (t) matT_lanes(W1p, w, H, dh8[1].data(), H, da8.data(), carried);
      for (int64_t k = 0; k < w; ++k)  // the directions entering now: layer 1's input, through W1's first rows
        for (int64_t g = 0; g < G; ++g) da8[(carried + k) * G + g] = W1[k * G + g] * inv[k];
      tangent_lanes(0, t, now, carried, dz8[0][1 - cur].data(), dz8[0][cur].data(), dh8[0].data(), P1, V1);
      matT_lanes(W2p, 0, H, dh8[0].data(), H, da8.data(), now);
      tangent_lanes(1, t, now, carried, dz8[1][1 - cur].data(), dz8[1][cur].data(), dh8[1].data(), P2, V2);
      cur = 1 - cur;
    }
    for (int64_t k = 0; k < 9; ++k)
      for (int64_t j = 0; j < D; ++j) {
        const T *wo = Wo + k * H, *dh = &dh8[1][j * H];
        vec acc = {};
        int64_t h = 0;
        for (; h + NV <= H; h += NV) acc += ldx<vec>(wo + h) * ldx<vec>(dh + h);
        T sum = T(0);
        for (int l = 0; l < NV; ++l) sum += acc[l];
        for (; h < H; ++h) sum += wo[h] * dh[h];
        const double v = double(sum * out_std[k]);
        J[k * D + j] = std::isfinite(v) ? v : 0.0;
      }
  }

  void jacobian(const double* q, double* J) override {
    for (int64_t j = 0; j < D; ++j) u[j] = (T(q[j]) - in_mean[j % w]) / in_std[j % w];
    const int64_t zs = (C + 3) * B, cs = 2 * C * B, ts = C * B;
    for (int64_t t = 0; t < steps; ++t) {
      // layer 1 reads [u_t | h2_{t-1}] (zero at the first step)
      std::copy(u.begin() + t * w, u.begin() + (t + 1) * w, x1.begin());
      if (t) std::copy(HB[1].begin() + (t - 1) * H, HB[1].begin() + t * H, x1.begin() + w);
      matvec(W1p, 0, t ? w + H : w, x1.data(), a.data());
      for (int64_t g = 0; g < G; ++g) a[g] += b1[g];
      step(a.data(), t ? &Z[0][(t - 1) * zs] : nullptr, &Z[0][t * zs], &CS[0][t * cs], &TAU[0][t * ts], &HB[0][t * H],
           P1, V1);
      matvec(W2p, 0, H, &HB[0][t * H], a.data());
      for (int64_t g = 0; g < G; ++g) a[g] += b2[g];
      step(a.data(), t ? &Z[1][(t - 1) * zs] : nullptr, &Z[1][t * zs], &CS[1][t * cs], &TAU[1][t * ts], &HB[1][t * H],
           P2, V2);
    }
    if (D <= L) return tangents_in_lanes(J);
    // forward mode: step t carries the A = (t+1)·w directions that have entered by then
    int cur = 0;
    for (int64_t t = 0; t < steps; ++t) {
      const int64_t Ap = t * w, A = Ap + w;
      if (t) matT(W1 + w * G, dh[1].data(), H, Ap, da.data());  // (into the first Ap of A columns below)
      if (t) {  // spread (G, Ap) to (G, A), the fresh directions last
        for (int64_t g = G - 1; g >= 0; --g)
          for (int64_t j = Ap - 1; j >= 0; --j) da[g * A + j] = da[g * Ap + j];
      }
      for (int64_t g = 0; g < G; ++g)
        for (int64_t k = 0; k < w; ++k) da[g * A + Ap + k] = W1[k * G + g] * inv[k];
      tangent(0, t, A, Ap, dz[0][1 - cur].data(), dz[0][cur].data(), dh[0].data(), P1, V1);
      matT(W2, dh[0].data(), H, A, da.data());
      tangent(1, t, A, Ap, dz[1][1 - cur].data(), dz[1][cur].data(), dh[1].data(), P2, V2);
      cur = 1 - cur;
    }
    for (int64_t k = 0; k < 9; ++k)
      for (int64_t j = 0; j < D; ++j) {
        T acc = T(0);
        for (int64_t h = 0; h < H; ++h) acc += Wo[k * H + h] * dh[1][h * D + j];
        const double v = double(acc * out_std[k]);
        J[k * D + j] = std::isfinite(v) ? v : 0.0;
      }
  }
};

std::unique_ptr<Linearisation> make_net(const NetSpec* net, int64_t dof) {
  if (!net) return nullptr;
  if (net->f32) return std::make_unique<GatedNet<float>>(*net, dof);
  return std::make_unique<GatedNet<double>>(*net, dof);
}

// Eigenpairs of a symmetric n x n matrix A (row-major, overwritten) by cyclic Jacobi rotations: the
// eigenvalues in lam, eigenvector i in column i of V (row-major), unsorted. For the 9 x 9 metric: accurate
// to a few ulps of the largest eigenvalue, as LAPACK's (torch.linalg.eigh)
void jacobi_eigen(double* A, int n, double* lam, double* V) {
  for (int i = 0; i < n; ++i)
    for (int j = 0; j < n; ++j) V[i * n + j] = i == j ? 1.0 : 0.0;
  for (int sweep = 0; sweep < 100; ++sweep) {
    double off = 0.0, diag = 0.0;
    for (int i = 0; i < n; ++i) {
      diag += A[i * n + i] * A[i * n + i];
      for (int j = i + 1; j < n; ++j) off += A[i * n + j] * A[i * n + j];
    }
    if (off <= 1e-36 * diag || off == 0.0) break;
    for (int p = 0; p < n - 1; ++p)
      for (int q = p + 1; q < n; ++q) {
        const double apq = A[p * n + q];
        if (apq == 0.0) continue;
        const double theta = (A[q * n + q] - A[p * n + p]) / (2.0 * apq);
        const double t = (theta >= 0 ? 1.0 : -1.0) / (std::fabs(theta) + std::sqrt(theta * theta + 1.0));
        const double c = 1.0 / std::sqrt(t * t + 1.0), sn = t * c;
        for (int k = 0; k < n; ++k) {  // A <- A G (columns p, q)
          const double akp = A[k * n + p], akq = A[k * n + q];
          A[k * n + p] = c * akp - sn * akq, A[k * n + q] = sn * akp + c * akq;
        }
        for (int k = 0; k < n; ++k) {  // A <- Gᵀ A (rows p, q)
          const double apk = A[p * n + k], aqk = A[q * n + k];
          A[p * n + k] = c * apk - sn * aqk, A[q * n + k] = sn * apk + c * aqk;
        }
        A[p * n + q] = A[q * n + p] = 0.0;
        for (int k = 0; k < n; ++k) {
          const double vkp = V[k * n + p], vkq = V[k * n + q];
          V[k * n + p] = c * vkp - sn * vkq, V[k * n + q] = sn * vkp + c * vkq;
        }
      }
  }
  for (int i = 0; i < n; ++i) lam[i] = A[i * n + i];
}

// solvers/ops.py gradient_metric for one row: M (9, 9) of J (9, dof). G = J_w J_wᵀ (J_w = W½ J, the locked
// joints' columns 0), s = max(tr G / pose_dof, 1e-12); `whiten` false: M = W / s; else M = W½ V (Λ + ε s)⁻¹
// Vᵀ W½ over the min(pose_dof, free joints) leading eigenpairs of G (eigenvalues clamped at 0; M does
// not depend on the eigenvectors' signs, nor on their basis within an eigenvalue), symmetrised; non-finite 0
void gradient_metric(const double* J, int64_t dof, const double* w, const double* sw, const bool* free, bool whiten,
                     int pose_dof, double eps, std::vector<double>& M) {
  M.assign(81, 0.0);
  std::vector<double> Jw(9 * dof);
  double G[81];
  int64_t nfree = 0;
  for (int64_t j = 0; j < dof; ++j) nfree += free[j];
  for (int k = 0; k < 9; ++k)
    for (int64_t j = 0; j < dof; ++j) Jw[k * dof + j] = free[j] ? J[k * dof + j] * sw[k] : 0.0;
  double tr = 0.0;
  for (int a = 0; a < 9; ++a)
    for (int b = 0; b < 9; ++b) {
      double acc = 0.0;
      for (int64_t j = 0; j < dof; ++j) acc += Jw[a * dof + j] * Jw[b * dof + j];
      G[a * 9 + b] = acc;
    }
  for (int a = 0; a < 9; ++a) tr += G[a * 9 + a];
  const double sc = std::max(tr / pose_dof, 1e-12);
  if (!whiten) {
    for (int a = 0; a < 9; ++a) M[a * 9 + a] = w[a] / sc;
  } else {
    double lam[9], V[81], inner[81];
    jacobi_eigen(G, 9, lam, V);
    int order[9] = {0, 1, 2, 3, 4, 5, 6, 7, 8};
    std::sort(order, order + 9, [&](int x, int y) { return lam[x] > lam[y]; });
    const int64_t k = std::min<int64_t>(pose_dof, nfree);
    for (int a = 0; a < 81; ++a) inner[a] = 0.0;
    for (int64_t i = 0; i < k; ++i) {
      const int c = order[i];
      const double d = std::max(lam[c], 0.0) + eps * sc;
      for (int a = 0; a < 9; ++a)
        for (int b = 0; b < 9; ++b) inner[a * 9 + b] += V[a * 9 + c] / d * V[b * 9 + c];
    }
    for (int a = 0; a < 9; ++a)
      for (int b = 0; b < 9; ++b) M[a * 9 + b] = sw[a] * (0.5 * (inner[a * 9 + b] + inner[b * 9 + a])) * sw[b];
  }
  for (double& v : M)
    if (!std::isfinite(v)) v = 0.0;
}

struct Row {
  std::vector<double> q, J, bq, hist;
  double pose[9], err[9], bpose[9];
  double pos_err = INF, rot_err = INF, sq = INF, obj = INF;  // the measured pose now
  double sobj = INF, lam = 0.0;                                // the solver's objective and λ
  double bpos = INF, brot = INF, bsq = INF, bscore = 0.0;      // the best pose so far
  bool conv = false, bconv = false, done = false, awake = true, stalled = false;
  bool pending = false;  // lm: the Jacobian to be taken at q when the row next steps (damped.py's settle)
  std::vector<double> prev, M;  // gradient: Φ(τ−1) for the momentum, the loss metric (9, 9)
  int64_t steps_since = 0, pooled = 0;  // lm: accepted steps since J was taken; beginnings from the pool
  double reference = INF, stall_ref = INF;
  int64_t since = 0, stall_since = 0, iterations = 0, queries = 0, attempts = 0;

  // A fresh row (every field as Row() has it, its vectors empty) that keeps its vectors' memory: a
  // thread's rows serve target after target and call after call (solve_targets), and near a seed their
  // allocations were a large part of the solve. `hist` reserved for `length` values (one per iteration)
  void reset(int64_t length) {
    std::vector<double> keep[] = {std::move(q), std::move(J), std::move(bq), std::move(hist), std::move(prev),
                                  std::move(M)};
    *this = Row();
    q = std::move(keep[0]), J = std::move(keep[1]), bq = std::move(keep[2]), hist = std::move(keep[3]);
    prev = std::move(keep[4]), M = std::move(keep[5]);
    for (std::vector<double>* v : {&q, &J, &bq, &hist, &prev, &M}) v->clear();
    hist.reserve(length);
  }
};

struct Target {
  const double* chain;
  int64_t dof;
  const Settings* s;
  const double* z;  // (9,)
  double Rz[9];
  const double* base;  // (dof,)
  const double* ranked = nullptr;  // lm's start pool: this target's (keep, dof) ranked members
  int64_t index;
  std::vector<double> scratch, qc, Jc, delta;
  std::vector<char> use;
  std::vector<int64_t> stepped, again;  // run's rows of an iteration (members: their memory kept)
  Linearisation* net = nullptr;  // lm: the learned model's Jacobian; exact (nullptr): the kinematics'

  double score(const Row& r) const {
    double e = r.pos_err + (s->position_only ? 0.0 : r.rot_err);
    if (std::isnan(e)) e = 1e5;
    if (std::isinf(e)) e = e > 0 ? 1e5 : -std::numeric_limits<double>::max();
    return (r.conv ? 0.0 : 1e6) + e;
  }

  // Problem.measure: the pose of q, its errors; the Jacobian with it (the exact linearisation)
  void measure(const double* q, double* pose, double* J, double& pe, double& re, bool& conv, double& sq,
               double& obj) {
    kin_row(chain, dof, q, pose, net ? nullptr : J);
    double d2 = 0.0;
    for (int k = 0; k < 3; ++k) d2 += (pose[k] - z[k]) * (pose[k] - z[k]);
    pe = std::sqrt(d2);
    double R[9], f = 0.0;
    pose_rotation(pose, R);
    for (int k = 0; k < 9; ++k) f += (R[k] - Rz[k]) * (R[k] - Rz[k]);
    re = 2.0 * std::asin(std::min(std::sqrt(f) / std::sqrt(8.0), 1.0));
    if (std::isnan(pe)) pe = INF;
    if (std::isnan(re)) re = INF;
    conv = pe <= s->pos_tol && (s->position_only || re <= s->rot_tol);
    sq = 0.0, obj = 0.0;
    for (int k = 0; k < 9; ++k) {
      const double e = z[k] - pose[k];
      sq += e * e;
      obj += s->w[k] * e * e;
    }
    sq /= 9.0;
  }

  // DampedSolver.reset (exact): λ, the Jacobian (taken with the pose) and the error γ (z − u)
  void reset_solver(Row& r) {
    r.lam = s->damping;
    r.sobj = 0.0;
    for (int k = 0; k < 9; ++k) {
      r.err[k] = s->gain[k] * (z[k] - r.pose[k]);
      r.sobj += s->w[k] * r.err[k] * r.err[k];
    }
  }

  void begin(Row& r, const double* q) {
    r.q.assign(q, q + dof);
    r.queries += 1;
    measure(r.q.data(), r.pose, r.J.data(), r.pos_err, r.rot_err, r.conv, r.sq, r.obj);
    r.pending = net != nullptr;
    r.steps_since = 0;
    reset_solver(r);
    if (s->gradient) r.prev = r.q;  // GradientSolver.reset: no momentum at a beginning
  }

  void keep_best(Row& r) {
    const double sc = score(r);
    if (sc < r.bscore) {
      r.bq = r.q;
      std::copy(r.pose, r.pose + 9, r.bpose);
      r.bpos = r.pos_err, r.brot = r.rot_err, r.bsq = r.sq, r.bconv = r.conv, r.bscore = sc;
    }
  }

  // `begins`: the row begins there (a lazy row's first draw does not: it takes no pool member)
  void random_start(Row& r, int64_t k, bool begins = true) {
    r.attempts += 1;
    const uint64_t key = s->keys ? s->keys[index] : (uint64_t)(s->first_target + index);
    const uint64_t keys[5] = {(uint64_t)s->seed, (uint64_t)s->stream, key, (uint64_t)k, (uint64_t)r.attempts};
    uint64_t h = 0;
    for (uint64_t key : keys) h = mix(h ^ key);
    for (int64_t j = 0; j < dof; ++j) {
      const double u = (double)(mix(h ^ mix((uint64_t)j)) >> 11) * (1.0 / 9007199254740992.0);
      qc[j] = s->free[j] ? s->lower[j] + u * (s->upper[j] - s->lower[j]) : base[j];
    }
    if (s->pool && begins) from_pool(r, k);
  }

  // the start pool's next member for restart row k, where it has one (out of line: the exact solve's
  // code, and so its rounding, stays as it was)
  __attribute__((noinline)) void from_pool(Row& r, int64_t k) {
    const int64_t m = k - s->pool_offset + (s->starts - 1) * r.pooled;
    if (m < s->keep) std::copy(ranked + m * dof, ranked + (m + 1) * dof, qc.begin());
    r.pooled += 1;
  }

  // lm's accepted step from r.q to qc (measured pose `pose`): a fresh Jacobian due, or Broyden's update
  __attribute__((noinline)) void lm_accept(Row& r, const double* pose) {
    if (++r.steps_since >= s->jacobian_every) r.pending = true, r.steps_since = 0;  // taken at the new joints
    else broyden(r, pose);
  }

  // damped.py's update_jacobian between fresh ones: Broyden's J += (du - J dq) dqᵀ / dqᵀdq, from the
  // accepted step dq = qc - q and the measured change du = pose - r.pose; non-finite entries 0
  __attribute__((noinline)) void broyden(Row& r, const double* pose) {
    double dq[64], nrm = 0.0;
    for (int64_t j = 0; j < dof; ++j) dq[j] = qc[j] - r.q[j], nrm += dq[j] * dq[j];
    nrm = std::max(nrm, 1e-300);
    for (int k = 0; k < 9; ++k) {
      double jd = 0.0;
      for (int64_t j = 0; j < dof; ++j) jd += r.J[k * dof + j] * dq[j];
      const double m = (pose[k] - r.pose[k]) - jd;
      for (int64_t j = 0; j < dof; ++j) {
        const double v = r.J[k * dof + j] + m * dq[j] / nrm;
        r.J[k * dof + j] = std::isfinite(v) ? v : 0.0;
      }
    }
  }

  // DampedSolver.step (exact) for one row: the damped step within the limits, kept if it lowers the error.
  // Always inlined into run, in both builds: the plain library and the extension inline it differently
  // otherwise (as the rest of the file grows), and the fused multiply-adds, so the last bits, follow
  __attribute__((always_inline)) inline void step(Row& r) {
    if (r.pending) {  // lm: the model's Jacobian at the joints the row steps from
      net->jacobian(r.q.data(), r.J.data());
      r.pending = false;
    }
    const bool* fr = s->free;
    for (int64_t j = 0; j < dof; ++j) use[j] = fr[j];
    damped_step(r.J.data(), r.err, s->sw, r.lam, use.data(), dof, delta.data(), scratch);
    bool blocked = false;
    for (int64_t j = 0; j < dof; ++j) {
      const bool b = (r.q[j] <= s->lower[j] && delta[j] < 0) || (r.q[j] >= s->upper[j] && delta[j] > 0);
      if (b && fr[j]) use[j] = 0;
      blocked |= b;
    }
    if (blocked) damped_step(r.J.data(), r.err, s->sw, r.lam, use.data(), dof, delta.data(), scratch);
    for (int64_t j = 0; j < dof; ++j)
      qc[j] = fr[j] ? std::min(std::max(r.q[j] + delta[j], s->lower[j]), s->upper[j]) : base[j];
    double pose[9], pe, re, sq, obj;
    bool conv;
    r.queries += 1;
    measure(qc.data(), pose, Jc.data(), pe, re, conv, sq, obj);
    double err[9], sobj = 0.0;
    for (int k = 0; k < 9; ++k) {
      err[k] = s->gain[k] * (z[k] - pose[k]);
      sobj += s->w[k] * err[k] * err[k];
    }
    const bool accept = (std::isfinite(sobj) && sobj < r.sobj) || conv;
    if (accept) {
      if (net) lm_accept(r, pose);
      std::copy(qc.begin(), qc.end(), r.q.begin());
      if (!net) std::swap(r.J, Jc);
      std::copy(pose, pose + 9, r.pose);
      std::copy(err, err + 9, r.err);
      r.pos_err = pe, r.rot_err = re, r.conv = conv, r.sq = sq, r.obj = obj, r.sobj = sobj;
      r.lam = std::max(r.lam * LAMBDA_DOWN, LAMBDA_MIN);
    } else {
      r.lam = std::min(r.lam * LAMBDA_UP, LAMBDA_MAX);
    }
  }

  // GradientSolver.step with feedback and one inner step, for one row: the gradient Jᵀ M (y − z̃) of the
  // loss at q, z̃ = y + γ (z − u), so y − z̃ = −γ (z − u) (the model's y cancels), J the model's Jacobian at
  // q (the loop's back-propagation there: the same gradient to rounding); the metric M refreshed first where
  // due (settle); the step capped at step_cap of a joint's range, the momentum added, the limits, the
  // locked joints held. Every step is taken (no acceptance test)
  __attribute__((noinline)) void gradient_step(Row& r) {
    net->jacobian(r.q.data(), r.J.data());
    if (r.pending) {
      gradient_metric(r.J.data(), dof, s->w, s->sw, s->free, s->metric_every > 0, s->position_only ? 3 : 6,
                      s->damping, r.M);
      r.pending = false;
    }
    double e[9], mg[9];
    for (int k = 0; k < 9; ++k) e[k] = -(s->gain[k] * (z[k] - r.pose[k]));
    for (int a = 0; a < 9; ++a) {
      double acc = 0.0;
      for (int b = 0; b < 9; ++b) acc += r.M[a * 9 + b] * e[b];
      mg[a] = acc;
    }
    double largest = 0.0;
    for (int64_t j = 0; j < dof; ++j) {
      double g = 0.0;
      for (int k = 0; k < 9; ++k) g += r.J[k * dof + j] * mg[k];
      if (!std::isfinite(g)) g = 0.0;
      delta[j] = s->free[j] ? s->eta * g : 0.0;
      const double span = std::max(s->upper[j] - s->lower[j], 1e-9);
      largest = std::max(largest, std::fabs(delta[j]) / span);
    }
    const double cap = std::min(s->step_cap / std::max(largest, 1e-300), 1.0);
    for (int64_t j = 0; j < dof; ++j) {
      const double q = r.q[j], v = (q - delta[j] * cap) + s->momentum * (q - r.prev[j]);
      qc[j] = s->free[j] ? std::min(std::max(v, s->lower[j]), s->upper[j]) : base[j];
    }
    std::swap(r.prev, r.q);
    r.q.assign(qc.begin(), qc.end());
    r.queries += 1;
    measure(r.q.data(), r.pose, nullptr, r.pos_err, r.rot_err, r.conv, r.sq, r.obj);
  }

  // the best error a row has visited (the score's error part), for the stall stop
  double best_error(const Row& r) const {
    if (r.bconv) return 0.0;
    const double e = r.bpos + (s->position_only ? 0.0 : r.brot);
    return std::isfinite(e) ? e : 1e5;
  }

  // the whole solve of this target's rows (loop.py's iteration, restricted to one target)
  void run(std::vector<Row>& rows, int64_t& ran) {
    const int64_t S = s->starts;
    qc.resize(dof), Jc.resize(9 * dof), delta.resize(dof), use.resize(dof);
    for (int64_t k = 0; k < S; ++k) {
      Row& r = rows[k];
      r.J.assign(9 * dof, 0.0);
      r.awake = !(s->lazy && k > 0);
      // start 0 at the base start, the others at their first random draw
      if (k == 0) std::copy(base, base + dof, qc.begin());
      else random_start(r, k, !(s->lazy && k > 0));
      if (r.awake) {
        begin(r, qc.data());
      } else {
        r.q = qc;
        std::fill(r.pose, r.pose + 9, 0.0);
      }
      r.bq = r.q;
      std::copy(r.pose, r.pose + 9, r.bpose);
      r.bpos = r.pos_err, r.brot = r.rot_err, r.bsq = r.sq, r.bconv = r.conv;
      r.bscore = score(r);
      r.reference = r.obj;
      r.stall_ref = best_error(r);
    }
    auto freeze = [&]() {
      bool solved = false;
      for (const Row& r : rows) solved |= r.conv;
      for (Row& r : rows) r.done = r.done || r.conv || solved;
    };
    auto record = [&]() {
      for (Row& r : rows) r.hist.push_back(r.bsq);
    };
    freeze();
    record();
    ran = 0;
    for (int64_t tau = 1; tau <= s->T; ++tau) {
      stepped.clear();
      for (int64_t k = 0; k < S; ++k)
        if (!rows[k].done && rows[k].awake) stepped.push_back(k);
      if (stepped.empty()) break;
      ran = tau;
      for (int64_t k : stepped) {
        Row& r = rows[k];
        if (s->gradient) gradient_step(r);
        else step(r);
        r.iterations = tau;
        keep_best(r);
      }
      freeze();
      if (S > 1 && s->patience && tau < s->T) {
        again.clear();
        bool first_stalled = false;
        for (int64_t k : stepped) {
          Row& r = rows[k];
          if (r.done) continue;
          const bool gained = r.obj < s->stall_gain * r.reference;
          if (gained) r.reference = r.obj;
          r.since = gained ? 0 : r.since + 1;
          if (r.since >= s->patience) {
            if (k > 0) again.push_back(k);
            else first_stalled = true;
          }
        }
        if (s->lazy && first_stalled)
          for (int64_t k = 1; k < S; ++k)
            if (!rows[k].awake && !rows[k].done) rows[k].awake = true, again.push_back(k);
        for (int64_t k : again) {
          Row& r = rows[k];
          keep_best(r);
          random_start(r, k);
          begin(r, qc.data());
          r.reference = r.obj, r.since = 0;
        }
        if (!again.empty()) freeze();
      }
      if (s->stall_after) {
        // the stall stop: a row whose best error has not improved by stall_rel in stall_after iterations
        for (Row& r : rows) {
          if (r.done || !r.awake) continue;
          const double e = best_error(r);
          if (e < (1.0 - s->stall_rel) * r.stall_ref) {
            r.stall_ref = e, r.stall_since = 0;
          } else if (++r.stall_since >= s->stall_after) {
            r.done = true, r.stalled = true;
          }
        }
        // asleep rows of a target whose awake rows are all frozen would never wake: they freeze too
        bool any = false;
        for (const Row& r : rows) any |= !r.done && r.awake;
        if (!any)
          for (Row& r : rows) r.done = true;
      }
      // GradientSolver.after_iteration: the metric refreshed at the joints the searching rows step from next
      if (s->gradient && s->metric_every && tau % s->metric_every == 0 && tau < s->T)
        for (int64_t k : stepped)
          if (!rows[k].done) rows[k].pending = true;
      record();
    }
  }
};

// A thread's working memory for solve_targets, reused by its next call (t's settings and model set per call)
struct Workspace {
  Target t;
  std::vector<Row> rows;
  std::vector<double> b;
};

// Where solve_targets writes the answers: q (N, dof), pose (N, 9), pos_err, rot_err (N,) and iterations,
// restart, queries, converged, stalled (N,), each contiguous (segments of one buffer per dtype)
struct Out {
  double *q, *pose, *pe, *re;
  int64_t *it, *rs, *qu, *co, *st;
};

// The layout of Out in two flat buffers, float64 (N * (dof + 11)) and int64 (N * 5)
Out layout(double* f, int64_t* n, int64_t N, int64_t dof) {
  return Out{f, f + N * dof, f + N * (dof + 9), f + N * (dof + 10), n, n + N, n + 2 * N, n + 3 * N, n + 4 * N};
}

// The exact solve of N targets with `starts` rows each (row k·N + i: start k of target i), from the
// base starts (N or 1, dof) projected onto the limits (their values are the locked joints'), written
// to `o`: the winner of each target first by success, then by its error. Returns each target's
// best-so-far MSE per iteration.
// `threads`: the plain library's (the extension runs on torch's).
std::vector<std::vector<double>> solve_targets(const Settings& s, const double* cp, int64_t dof, const double* tp,
                                               const double* bp, int64_t base_rows, const Out& o, const NetSpec* net = nullptr,
                                               int64_t threads = 1) {
  const int64_t N = s.N, S = s.starts;
  std::vector<std::vector<double>> curves(N);
  parallel_rows(N, 1, threads, [&](int64_t i0, int64_t i1) {
    // the thread's target, rows and start, kept from call to call for their vectors' memory (every value
    // is set afresh: Row::reset, run); the thread's own, so calls in other threads do not share them
    thread_local Workspace ws;
    Target& t = ws.t;
    t.chain = cp, t.dof = dof, t.s = &s;
    const std::unique_ptr<Linearisation> model = make_net(net, dof);  // one per thread: its scratch buffers
    t.net = model.get();
    std::vector<Row>& rows = ws.rows;
    int64_t ran = 0;
    std::vector<double>& b = ws.b;
    b.resize(dof);
    rows.resize(S);  // exactly S: run's loops go over every row
    const int64_t length = std::min<int64_t>(s.T + 1, 1024);
    for (int64_t i = i0; i < i1; ++i) {
      const double* bi = bp + dof * (base_rows == 1 ? 0 : i);
      for (int64_t j = 0; j < dof; ++j) b[j] = std::min(std::max(bi[j], s.lower[j]), s.upper[j]);
      t.z = tp + 9 * i, t.base = b.data(), t.index = i;
      t.ranked = s.pool ? s.pool + i * s.keep * dof : nullptr;
      pose_rotation(t.z, t.Rz);
      for (Row& r : rows) r.reset(length);
      t.run(rows, ran);
      int64_t win = 0;
      for (int64_t k = 1; k < S; ++k)
        if (rows[k].bscore < rows[win].bscore) win = k;
      const Row& r = rows[win];
      std::copy(r.bq.begin(), r.bq.end(), o.q + dof * i);
      kin_row(cp, dof, r.bq.data(), o.pose + 9 * i, nullptr);
      o.pe[i] = r.bpos, o.re[i] = r.brot;
      o.it[i] = r.iterations, o.rs[i] = win, o.co[i] = r.bconv, o.st[i] = r.stalled && !r.bconv;
      int64_t qsum = 0;
      for (const Row& x : rows) qsum += x.queries;
      o.qu[i] = qsum;
      // a lazy restart row that wins has no record before it woke: its target's first start shows there
      std::vector<double>& c = curves[i];
      c = r.hist;
      for (size_t k = 0; k < c.size(); ++k)
        if (std::isinf(c[k])) c[k] = rows[0].hist[k];
    }
    t.net = nullptr;  // the model is this call's
  });
  return curves;
}

// each target's best-so-far MSE per iteration, its last value repeated (the loop's trace_mse), at
// `tr` with row stride `ts`; the curve (their mean) at `cu` with stride `cs`. Past the longest curve every
// row is the one before (the same values, so the same sum and mean): written as constants, not summed and
// divided again (near a seed a solve runs a few of its iterations, and the rest was 7 % of its time, by perf)
void fill_trace(const std::vector<std::vector<double>>& curves, int64_t length, double* tr, int64_t ts, double* cu,
                int64_t cs) {
  const int64_t N = (int64_t)curves.size();
  int64_t longest = 1;  // (one row at least: the mean of no targets is computed as it was)
  for (const std::vector<double>& c : curves) longest = std::max<int64_t>(longest, (int64_t)c.size());
  const int64_t summed = std::min(length, longest);
  for (int64_t t = 0; t < summed; ++t) {
    double sum = 0.0;
    for (int64_t i = 0; i < N; ++i) {
      const std::vector<double>& c = curves[i];
      const double v = c[std::min<int64_t>(t, (int64_t)c.size() - 1)];
      tr[t * ts + i] = v, sum += v;
    }
    cu[t * cs] = sum / (double)N;
  }
  if (summed < 1) return;
  const double mean = cu[(summed - 1) * cs];
  for (int64_t t = summed; t < length; ++t) {  // row by row, as above (a batch's rows are long)
    for (int64_t i = 0; i < N; ++i) tr[t * ts + i] = curves[i].back();
    cu[t * cs] = mean;
  }
}


// units.pose9_to_metres: [x, y, z (metres), qx, qy, qz, qw] of 9-vectors (N, 9): the rotation rebuilt
// from the axes (z first), Shepperd's quaternion (the largest of the four roots), w > 0 or, for a half
// turn (|w| <= half_turn_w), the largest component positive
void xyzquat_rows(const double* a, int64_t N, double scale, double half_turn_w, double* o) {
  for (int64_t n = 0; n < N; ++n, a += 9, o += 7) {
    double z[3] = {a[3], a[4], a[5]}, x[3] = {a[6], a[7], a[8]}, y[3];
    const double nz = std::sqrt(z[0] * z[0] + z[1] * z[1] + z[2] * z[2]);
    for (double& v : z) v /= nz;
    const double d = x[0] * z[0] + x[1] * z[1] + x[2] * z[2];
    for (int k = 0; k < 3; ++k) x[k] -= d * z[k];
    const double nx = std::sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2]);
    for (double& v : x) v /= nx;
    cross(z, x, y);
    // R = [x y z] (columns): r_ij = column j's component i
    const double r00 = x[0], r01 = y[0], r02 = z[0], r10 = x[1], r11 = y[1], r12 = z[1], r20 = x[2], r21 = y[2],
                 r22 = z[2];
    const double t[4] = {1 + r00 + r11 + r22, 1 + r00 - r11 - r22, 1 - r00 + r11 - r22, 1 - r00 - r11 + r22};
    int k = 0;
    for (int i = 1; i < 4; ++i)
      if (t[i] > t[k]) k = i;
    const double s = 2.0 * std::sqrt(std::max(t[k], 1e-300)), big = s * s / 4;
    double q[4];  // x, y, z, w
    if (k == 0) q[0] = r21 - r12, q[1] = r02 - r20, q[2] = r10 - r01, q[3] = big;
    else if (k == 1) q[0] = big, q[1] = r01 + r10, q[2] = r02 + r20, q[3] = r21 - r12;
    else if (k == 2) q[0] = r01 + r10, q[1] = big, q[2] = r12 + r21, q[3] = r02 - r20;
    else q[0] = r02 + r20, q[1] = r12 + r21, q[2] = big, q[3] = r10 - r01;
    for (double& v : q) v /= s;
    const double nq = std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    for (double& v : q) v /= nq;
    int m = 0;
    for (int i = 1; i < 4; ++i)
      if (std::fabs(q[i]) > std::fabs(q[m])) m = i;
    const double ref = std::fabs(q[3]) > half_turn_w ? q[3] : q[m];
    const double sign = ref > 0 ? 1.0 : (ref < 0 ? -1.0 : 0.0);
    o[0] = a[0] * scale, o[1] = a[1] * scale, o[2] = a[2] * scale;
    for (int i = 0; i < 4; ++i) o[3 + i] = q[i] * sign;
  }
}



// The settings of the plain buffers' solves: fparams `f` = [damping, pos_tol, rot_tol, stall gain, stall rel,
// position_only], iparams `n` = [lazy, (unused), starts, iterations, patience, stall_after, seed, stream,
// (unused), pad_limit] and, for lm (`lm`), n[10] = jacobian_every (fast_exact._settings_arrays); `sw` holds
// the square roots of the weights for the settings' lifetime
Settings plain_settings(const double* f, const int64_t* n, int64_t N, int64_t first, const double* weights,
                        const double* gains, const double* lo, const double* hi, const bool* free, bool lm,
                        std::vector<double>& sw) {
  sw.assign(9, 0.0);
  for (int k = 0; k < 9; ++k) sw[k] = std::sqrt(weights[k]);
  Settings s{f[0], f[1], f[2], f[3], f[4], f[5] != 0.0, n[0] != 0, N, n[2], n[3], n[4], n[5], n[6], n[7],
             first, n[9], weights, sw.data(), gains, lo, hi, free};
  if (lm) s.jacobian_every = std::max<int64_t>(n[10], 1);
  return s;
}

// The API's one call per solve (fast_exact.MetresSolve, through ctypes: no dispatcher, no tensors):
// poses (N, 3 | 7) in metres and x, y, z, w quaternions checked and made 9-vectors
// (units.poses_from_metres), solved (solve_targets), whole turns moved to the equivalent nearest the
// start (kinematics.nearest_equivalent, where `turns`), the achieved poses made metres and quaternions
// again (pose_to_xyzquat). `base` (R, dof), R = 1 or N. `checks` = [scale, max coordinate, reach (arm
// lengths), start slack, half-turn w]; fparams and iparams as exact_solve's (lm's 11, the last its
// jacobian_every). Writes float64 `fb` [q (N,
// dof), pose (N, 9), pos_err (N), rot_err (N), xyzquat (N, 7), targets (N, 9)], int64 `nb` [iterations,
// restart, queries, converged, stalled (N each)] and float64 `tb` [curve (tlen), trace (tlen, N)], tlen =
// iterations + 1 (at most pad_limit). Returns 0; 1 where the reference path would refuse or warn (a
// non-finite or absurd number, a zero quaternion, a target beyond the reach, a start outside the
// limits: the caller then takes that path, which says why); 2 on shapes it cannot take.
int64_t solve_metres(const NetSpec* net, const double* chain, int64_t dof, const double* poses, int64_t N, int64_t W,
                                            const double* b, int64_t R, const double* lo, const double* hi,
                                            const bool* free, const double* weights, const double* gains,
                                            const double* f, const int64_t* n, const bool* turns, const double* c,
                                            double* fb, int64_t* nb, double* tb, int64_t tlen) {
  if (N <= 0 || dof <= 0 || !(W == 3 || W == 7) || !(R == 1 || R == N)) return 2;
  const double scale = c[0], max_coord = c[1], reach = c[2], slack = c[3], half_turn_w = c[4];
  for (int64_t k = 0; k < R * dof; ++k) {
    const int64_t j = k % dof;
    if (!std::isfinite(b[k]) || b[k] < lo[j] - slack || b[k] > hi[j] + slack) return 1;
  }
  double *xyzquat = fb + N * (dof + 11), *targets = fb + N * (dof + 18);
  const double* a = poses;
  double* z = targets;
  for (int64_t i = 0; i < N; ++i, a += W, z += 9) {
    double r2 = 0.0;
    for (int k = 0; k < 3; ++k) {
      if (!std::isfinite(a[k]) || std::fabs(a[k]) > max_coord) return 1;
      z[k] = a[k] / scale;
      if (std::fabs(z[k]) > max_coord) return 1;
      r2 += z[k] * z[k];
    }
    if (!(std::sqrt(r2) <= reach)) return 1;
    double x = 0.0, y = 0.0, qz = 0.0, w = 1.0;
    if (W == 7) {
      double big = 0.0;
      for (int k = 3; k < 7; ++k) {
        if (!std::isfinite(a[k])) return 1;
        big = std::max(big, std::fabs(a[k]));
      }
      // units.normalise_quaternions: scaled by the largest component first (no overflow)
      const double sc = big > 0 ? big : 1.0;
      const double u[4] = {a[3] / sc, a[4] / sc, a[5] / sc, a[6] / sc};
      const double inner = std::sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2] + u[3] * u[3]);
      if (!(big * inner >= 1e-9)) return 1;
      x = u[0] / inner, y = u[1] / inner, qz = u[2] / inner, w = u[3] / inner;
    }
    // units.quat_to_matrix's columns 2 (z axis) and 0 (x axis)
    z[3] = 2 * (x * qz + y * w), z[4] = 2 * (y * qz - x * w), z[5] = 1 - 2 * (x * x + y * y);
    z[6] = 1 - 2 * (y * y + qz * qz), z[7] = 2 * (x * y + qz * w), z[8] = 2 * (x * qz - y * w);
  }
  std::vector<double> sw;
  const Settings s = plain_settings(f, n, N, 0, weights, gains, lo, hi, free, net != nullptr, sw);
  if (tlen != s.T + 1 || tlen > s.pad_limit) return 2;
  const Out o = layout(fb, nb, N, dof);
  const auto curves = solve_targets(s, chain, dof, targets, b, R, o, net);
  fill_trace(curves, tlen, tb + tlen, N, tb, 1);
  constexpr double TURN = 6.283185307179586;  // kinematics.TURN
  for (int64_t i = 0; i < N; ++i)  // kinematics.nearest_equivalent, to the start projected onto the limits
    for (int64_t j = 0; j < dof; ++j) {
      if (!turns[j]) continue;
      double& v = o.q[i * dof + j];
      const double ref = std::min(std::max(b[(R == 1 ? 0 : i) * dof + j], lo[j]), hi[j]);
      double e = v + TURN * std::nearbyint((ref - v) / TURN);
      e = e - TURN * std::ceil(std::max(e - hi[j], 0.0) / TURN) + TURN * std::ceil(std::max(lo[j] - e, 0.0) / TURN);
      if (e >= lo[j] - 1e-9 && e <= hi[j] + 1e-9) v = std::min(std::max(e, lo[j]), hi[j]);
    }
  xyzquat_rows(o.pose, N, scale, half_turn_w, xyzquat);
  return 0;
}

// The exact solve (`net` null) or lm solve (`net` the model: lm_solve's without a start pool) of N 9-vector
// targets `tp` (exact_solve's, on plain buffers: solve_targets with the settings of fparams `f` and iparams
// `n`, the first target's index `first`, on `threads` threads), written as solve_metres
// writes it: float64 `fb` [q (N, dof), pose (N, 9), pos_err, rot_err (N)], int64 `nb` [iterations,
// restart, queries, converged, stalled (N each)], float64 `tb` [curve (tlen), trace (tlen, N)]; whole
// turns are the caller's (fast_exact.plain_kernel). Returns 0, or 2 on shapes it cannot take (tlen must
// be iterations + 1, at most pad_limit: longer runs take the extension's exact_solve).
int64_t solve_nine(const NetSpec* net, const double* chain, int64_t dof, const double* tp, int64_t N, const double* b,
                   int64_t R, const double* lo, const double* hi, const bool* free, const double* weights,
                   const double* gains, const double* f, const int64_t* n, int64_t first, int64_t threads, double* fb,
                   int64_t* nb, double* tb, int64_t tlen, const uint64_t* keys) {
  if (N <= 0 || dof <= 0 || !(R == 1 || R == N) || threads < 1) return 2;
  std::vector<double> sw;
  Settings s = plain_settings(f, n, N, first, weights, gains, lo, hi, free, net != nullptr, sw);
  s.keys = keys;
  if (tlen != s.T + 1 || tlen > s.pad_limit) return 2;
  const auto curves = solve_targets(s, chain, dof, tp, b, R, layout(fb, nb, N, dof), net, threads);
  fill_trace(curves, tlen, tb + tlen, N, tb, 1);
  return 0;
}

// The gradient solve of N 9-vector targets (solve_nine's arguments, outputs and returns, the model `net`):
// solvers/gradient.py's step in solve_targets' loop, with fparams f[6..8] = [eta, momentum, step_cap] and
// iparams n[11..13] = [metric_every, feedback, inner_steps] besides lm's (f[0], damping, is the metric's ε);
// only with feedback and one inner step (returns 2 otherwise: the loop runs the others)
int64_t gradient_nine(const NetSpec* net, const DcmikSolveArgs* a) {
  if (a->N <= 0 || a->dof <= 0 || !(a->R == 1 || a->R == a->N) || a->threads < 1) return 2;
  if (a->n[12] != 1 || a->n[13] != 1 || a->n[11] < 0) return 2;
  std::vector<double> sw;
  Settings s = plain_settings(a->f, a->n, a->N, a->first, a->weights, a->gains, a->lo, a->hi, a->free, true, sw);
  s.gradient = true, s.eta = a->f[6], s.momentum = a->f[7], s.step_cap = a->f[8], s.metric_every = a->n[11];
  s.keys = a->keys;
  if (a->tlen != s.T + 1 || a->tlen > s.pad_limit) return 2;
  const auto curves =
      solve_targets(s, a->chain, a->dof, a->targets, a->b, a->R, layout(a->fb, a->nb, a->N, a->dof), net, a->threads);
  fill_trace(curves, a->tlen, a->tb + a->tlen, a->N, a->tb, 1);
  return 0;
}

// lm's model from a DcmikSolveArgs' `net` (13 addresses, V null for the LSTM) and `dims` [B, C, w, float32],
// or false where they cannot describe one for `dof` joint values
bool net_of(const DcmikSolveArgs* a, NetSpec& spec) {
  if (!a->net || !a->dims) return false;
  for (int i = 0; i < 13; ++i) {
    spec.p[i] = a->net[i];
    if (!spec.p[i] && i != 3 && i != 7) return false;
  }
  spec.B = a->dims[0], spec.C = a->dims[1], spec.w = a->dims[2], spec.f32 = a->dims[3] != 0;
  return spec.B > 0 && spec.C > 0 && spec.w > 0 && a->dof % spec.w == 0;
}

}  // namespace

// the exact solve of poses in metres (fast_exact.MetresSolve, exact)
extern "C" __attribute__((visibility("default"))) int64_t dcmik_exact_solve_metres(const DcmikSolveArgs* a) {
  return solve_metres(nullptr, a->chain, a->dof, a->targets, a->N, a->W, a->b, a->R, a->lo, a->hi, a->free,
                      a->weights, a->gains, a->f, a->n, a->turns, a->c, a->fb, a->nb, a->tb, a->tlen);
}

// solve_nine (fast_exact.plain_kernel: the application layer's exact solve without torch)
extern "C" __attribute__((visibility("default"))) int64_t dcmik_exact_solve_nine(const DcmikSolveArgs* a) {
  return solve_nine(nullptr, a->chain, a->dof, a->targets, a->N, a->b, a->R, a->lo, a->hi, a->free, a->weights,
                    a->gains, a->f, a->n, a->first, a->threads, a->fb, a->nb, a->tb, a->tlen, a->keys);
}

// dcmik_exact_solve_metres with lm_solve's step (fast_exact.MetresSolve, lm; dcmik_model_solve)
extern "C" __attribute__((visibility("default"))) int64_t dcmik_lm_solve_metres(const DcmikSolveArgs* a) {
  NetSpec spec{};
  if (!net_of(a, spec)) return 2;
  return solve_metres(&spec, a->chain, a->dof, a->targets, a->N, a->W, a->b, a->R, a->lo, a->hi, a->free, a->weights,
                      a->gains, a->f, a->n, a->turns, a->c, a->fb, a->nb, a->tb, a->tlen);
}

// dcmik_exact_solve_nine with lm_solve's step (the torch-free lm solve of 9-vectors)
extern "C" __attribute__((visibility("default"))) int64_t dcmik_lm_solve_nine(const DcmikSolveArgs* a) {
  NetSpec spec{};
  if (!net_of(a, spec)) return 2;
  return solve_nine(&spec, a->chain, a->dof, a->targets, a->N, a->b, a->R, a->lo, a->hi, a->free, a->weights,
                    a->gains, a->f, a->n, a->first, a->threads, a->fb, a->nb, a->tb, a->tlen, a->keys);
}

// gradient_nine (the torch-free gradient solve of 9-vectors with feedback and one inner step)
extern "C" __attribute__((visibility("default"))) int64_t dcmik_gradient_solve_nine(const DcmikSolveArgs* a) {
  NetSpec spec{};
  if (!net_of(a, spec)) return 2;
  return gradient_nine(&spec, a);
}

// fk_jac on plain buffers: pose (B, 9) and, where J is not null, J (B, 9, dof) of q (B, dof)
extern "C" __attribute__((visibility("default"))) void dcmik_fk_jac(const double* chain, int64_t dof, const double* q,
                                                                    int64_t B, double* pose, double* J) {
  for (int64_t b = 0; b < B; ++b) kin_row(chain, dof, q + b * dof, pose + 9 * b, J ? J + 9 * dof * b : nullptr);
}

// pose_to_xyzquat on plain buffers: out (N, 7) of pose (N, 9)
extern "C" __attribute__((visibility("default"))) void dcmik_pose_to_xyzquat(const double* pose, int64_t N, double scale,
                                                                             double half_turn_w, double* out) {
  xyzquat_rows(pose, N, scale, half_turn_w, out);
}

// --- the torch extension's tensor ops (not in the plain library) ----------------------------------
#ifndef DCMIK_PLAIN
namespace {

// The length of the curves: iterations + 1 where that is at most pad_limit, else the longest run
int64_t curve_length(const Settings& s, const std::vector<std::vector<double>>& curves) {
  int64_t longest = 0;
  for (const auto& c : curves) longest = std::max<int64_t>(longest, (int64_t)c.size());
  return s.T + 1 <= s.pad_limit ? s.T + 1 : longest;
}

void check_chain(const at::Tensor& q, const at::Tensor& chain) {
  TORCH_CHECK(q.scalar_type() == at::kDouble && chain.scalar_type() == at::kDouble, "fastkin: float64 only");
  TORCH_CHECK(q.device().is_cpu() && chain.device().is_cpu(), "fastkin: CPU tensors only");
  TORCH_CHECK(chain.dim() == 2 && chain.size(1) == W && chain.size(0) == q.size(-1) + 1, "fastkin: bad chain");
}

at::Tensor fk(const at::Tensor& q_in, const at::Tensor& chain_in) {
  check_chain(q_in, chain_in);
  const at::Tensor q = q_in.contiguous(), chain = chain_in.contiguous();
  const int64_t dof = q.size(-1), B = q.numel() / std::max<int64_t>(dof, 1);
  auto sizes = q.sizes().vec();
  sizes.back() = 9;
  at::Tensor pose = at::empty(sizes, q.options());
  const double *qp = q.data_ptr<double>(), *c = chain.data_ptr<double>();
  double* out = pose.data_ptr<double>();
  at::parallel_for(0, B, 256, [&](int64_t b0, int64_t b1) {
    for (int64_t b = b0; b < b1; ++b) kin_row(c, dof, qp + b * dof, out + 9 * b, nullptr);
  });
  return pose;
}

std::tuple<at::Tensor, at::Tensor> fk_jac(const at::Tensor& q_in, const at::Tensor& chain_in) {
  check_chain(q_in, chain_in);
  TORCH_CHECK(q_in.dim() == 2, "fastkin: q must be (B, dof)");
  const at::Tensor q = q_in.contiguous(), chain = chain_in.contiguous();
  const int64_t B = q.size(0), dof = q.size(1);
  at::Tensor pose = at::empty({B, 9}, q.options()), J = at::empty({B, 9, dof}, q.options());
  const double *qp = q.data_ptr<double>(), *c = chain.data_ptr<double>();
  double *po = pose.data_ptr<double>(), *Jo = J.data_ptr<double>();
  at::parallel_for(0, B, 64, [&](int64_t b0, int64_t b1) {
    for (int64_t b = b0; b < b1; ++b) kin_row(c, dof, qp + b * dof, po + 9 * b, Jo + 9 * dof * b);
  });
  return {pose, J};
}

Settings make_settings(const at::Tensor& fp, const at::Tensor& ip, const at::Tensor& weights, const at::Tensor& gains,
                       const at::Tensor& lower, const at::Tensor& upper, const at::Tensor& free_t, std::vector<double>& sw,
                       int64_t n_targets, int64_t first_target) {
  const double* f = fp.data_ptr<double>();
  const int64_t* n = ip.data_ptr<int64_t>();
  sw.assign(9, 0.0);
  for (int k = 0; k < 9; ++k) sw[k] = std::sqrt(weights.data_ptr<double>()[k]);
  Settings s{f[0], f[1], f[2], f[3], f[4], f[5] != 0.0, n[0] != 0, n_targets, n[2], n[3], n[4], n[5], n[6], n[7],
             first_target, n[9], weights.data_ptr<double>(), sw.data(), gains.data_ptr<double>(),
             lower.data_ptr<double>(), upper.data_ptr<double>(), free_t.data_ptr<bool>()};
  if (ip.numel() > 10) s.jacobian_every = std::max<int64_t>(n[10], 1);
  return s;
}

// The exact solve of N targets (solve_targets). Returns [q (N, dof), pose (N, 9), pos_err, rot_err (N,),
// iterations, restart, queries (N,) int64, converged, stalled (N,) bool, curve (length,), trace (length, N)]:
// what loop.solve returns.
std::vector<at::Tensor> damped_solve(const NetSpec* net, const at::Tensor& chain_in, const at::Tensor& targets_in, const at::Tensor& base_in, const at::Tensor& lower_in, const at::Tensor& upper_in,
                                    const at::Tensor& free_in, const at::Tensor& weights_in, const at::Tensor& gains_in,
                                    const at::Tensor& fparams_in, const at::Tensor& iparams_in, int64_t n_targets,
                                    int64_t first_target, const at::Tensor* pool = nullptr, int64_t pool_offset = 0) {
  const at::Tensor chain = chain_in.contiguous(), targets = targets_in.contiguous();
  const at::Tensor base = base_in.contiguous(), lower = lower_in.contiguous(), upper = upper_in.contiguous();
  const at::Tensor free_t = free_in.to(at::kBool).contiguous(), weights = weights_in.contiguous();
  const at::Tensor gains = gains_in.contiguous(), fp = fparams_in.contiguous(), ip = iparams_in.contiguous();
  check_chain(base, chain);
  const int64_t dof = base.size(1);
  std::vector<double> sw;
  Settings s = make_settings(fp, ip, weights, gains, lower, upper, free_t, sw, n_targets, first_target);
  const int64_t N = s.N;
  TORCH_CHECK(targets.size(0) == N && (base.size(0) == N || base.size(0) == 1) && targets.size(1) == 9,
              "fastkin: bad solve shapes");
  if (pool && pool->numel()) {  // lm's start pool: (N, keep, dof) float64, contiguous
    TORCH_CHECK(pool->dim() == 3 && pool->size(0) == N && pool->size(2) == dof && pool->is_contiguous() &&
                    pool->scalar_type() == at::kDouble,
                "fastkin: bad start pool");
    s.pool = pool->data_ptr<double>(), s.keep = pool->size(1), s.pool_offset = pool_offset;
  }
  auto f64 = targets.options();
  // one buffer per dtype, split into contiguous views (a tensor each would cost its allocation)
  at::Tensor fbuf = at::empty({N * (dof + 11)}, f64), nbuf = at::empty({N * 5}, f64.dtype(at::kLong));
  const auto curves = solve_targets(s, chain.data_ptr<double>(), dof, targets.data_ptr<double>(),
                                    base.data_ptr<double>(), base.size(0),
                                    layout(fbuf.data_ptr<double>(), nbuf.data_ptr<int64_t>(), N, dof), net);
  const int64_t length = curve_length(s, curves);
  at::Tensor trace = at::empty({length, N}, f64), curve = at::empty({length}, f64);
  fill_trace(curves, length, trace.data_ptr<double>(), N, curve.data_ptr<double>(), 1);
  return {fbuf.narrow(0, 0, N * dof).view({N, dof}), fbuf.narrow(0, N * dof, N * 9).view({N, 9}),
          fbuf.narrow(0, N * (dof + 9), N), fbuf.narrow(0, N * (dof + 10), N), nbuf.narrow(0, 0, N),
          nbuf.narrow(0, N, N), nbuf.narrow(0, 2 * N, N), nbuf.narrow(0, 3 * N, N).to(at::kBool),
          nbuf.narrow(0, 4 * N, N).to(at::kBool), curve, trace};
}

at::Tensor pose_to_xyzquat(const at::Tensor& pose_in, double scale, double half_turn_w) {
  TORCH_CHECK(pose_in.scalar_type() == at::kDouble && pose_in.device().is_cpu(), "fastkin: CPU float64 only");
  TORCH_CHECK(pose_in.dim() == 2 && pose_in.size(1) == 9, "fastkin: poses must be (N, 9)");
  const at::Tensor pose = pose_in.contiguous();
  const int64_t N = pose.size(0);
  at::Tensor out = at::empty({N, 7}, pose.options());
  xyzquat_rows(pose.data_ptr<double>(), N, scale, half_turn_w, out.data_ptr<double>());
  return out;
}

std::vector<at::Tensor> exact_solve(const at::Tensor& chain, const at::Tensor& targets, const at::Tensor& base,
                                    const at::Tensor& lower, const at::Tensor& upper, const at::Tensor& free,
                                    const at::Tensor& weights, const at::Tensor& gains, const at::Tensor& fparams,
                                    const at::Tensor& iparams, int64_t n_targets, int64_t first_target) {
  return damped_solve(nullptr, chain, targets, base, lower, upper, free, weights, gains, fparams, iparams, n_targets,
                      first_target);
}

// lm_solve's model from its 13 tensors (each contiguous, kept alive by the caller meanwhile)
NetSpec net_spec(const std::vector<at::Tensor>& net, int64_t dof) {
  TORCH_CHECK(net.size() == 13, "fastkin: a gated model is 13 tensors");
  const auto dt = net[0].scalar_type();
  TORCH_CHECK(dt == at::kFloat || dt == at::kDouble, "fastkin: a float model");
  NetSpec spec{};
  for (int i = 0; i < 13; ++i) {
    TORCH_CHECK(!net[i].numel() || (net[i].scalar_type() == dt && net[i].is_contiguous()), "fastkin: model tensors");
    spec.p[i] = net[i].numel() ? net[i].data_ptr() : nullptr;
  }
  spec.C = net[2].size(1), spec.B = net[2].size(2), spec.w = net[10].numel(), spec.f32 = dt == at::kFloat;
  TORCH_CHECK(net[0].size(1) == 3 * spec.B + spec.B * spec.C && dof % spec.w == 0, "fastkin: model shapes");
  return spec;
}

std::vector<at::Tensor> contiguous(at::TensorList xs) {
  std::vector<at::Tensor> out;
  for (const at::Tensor& x : xs) out.push_back(x.contiguous());
  return out;
}

// The lm solve (solvers/damped.py's lm step with feedback, a fresh Jacobian every iparams[10] accepted
// steps and Broyden's update between, one model step per measurement): exact_solve's loop with the
// Jacobian of the gated model `net` in place of the kinematics'; the measured pose stays the
// kinematics'. `pool` (N, keep, dof): the start pool's ranked members (loop.py's start_pool), or none.
std::vector<at::Tensor> lm_solve(const at::Tensor& chain, const at::Tensor& targets, const at::Tensor& base,
                                 const at::Tensor& lower, const at::Tensor& upper, const at::Tensor& free,
                                 const at::Tensor& weights, const at::Tensor& gains, const at::Tensor& fparams,
                                 const at::Tensor& iparams, int64_t n_targets, int64_t first_target,
                                 at::TensorList net_in, const std::optional<at::Tensor>& pool_in, int64_t pool_offset) {
  const std::vector<at::Tensor> net = contiguous(net_in);
  const NetSpec spec = net_spec(net, base.size(1));
  const at::Tensor pool = pool_in ? pool_in->to(at::kDouble).contiguous() : at::Tensor();
  return damped_solve(&spec, chain, targets, base, lower, upper, free, weights, gains, fparams, iparams, n_targets,
                      first_target, pool_in ? &pool : nullptr, pool_offset);
}

// lm_solve's Jacobian of the model `net` at the rows of q (N, dof) float64: J (N, 9, dof) float64 (for tests)
at::Tensor net_jacobian(const at::Tensor& q_in, at::TensorList net_in) {
  const at::Tensor q = q_in.to(at::kDouble).contiguous();
  const int64_t N = q.size(0), dof = q.size(1);
  const std::vector<at::Tensor> net = contiguous(net_in);
  const NetSpec spec = net_spec(net, dof);
  const std::unique_ptr<Linearisation> model = make_net(&spec, dof);
  at::Tensor J = at::empty({N, 9, dof}, q.options());
  for (int64_t i = 0; i < N; ++i) model->jacobian(q.data_ptr<double>() + i * dof, J.data_ptr<double>() + i * 9 * dof);
  return J;
}

}  // namespace

TORCH_LIBRARY(dcmik_fastkin, m) {
  m.def("fk(Tensor q, Tensor chain) -> Tensor");
  m.def("fk_jac(Tensor q, Tensor chain) -> (Tensor, Tensor)");
  m.def("pose_to_xyzquat(Tensor pose, float scale, float half_turn_w) -> Tensor");
  m.def(
      "exact_solve(Tensor chain, Tensor targets, Tensor base, Tensor lower, Tensor upper, Tensor free, "
      "Tensor weights, Tensor gains, Tensor fparams, Tensor iparams, int n_targets, int first_target) -> Tensor[]");
  m.def(
      "lm_solve(Tensor chain, Tensor targets, Tensor base, Tensor lower, Tensor upper, Tensor free, "
      "Tensor weights, Tensor gains, Tensor fparams, Tensor iparams, int n_targets, int first_target, "
      "Tensor[] net, Tensor? pool=None, int pool_offset=0) -> Tensor[]");
  m.def("net_jacobian(Tensor q, Tensor[] net) -> Tensor");
}

TORCH_LIBRARY_IMPL(dcmik_fastkin, CPU, m) {
  m.impl("fk", &fk);
  m.impl("fk_jac", &fk_jac);
  m.impl("pose_to_xyzquat", &pose_to_xyzquat);
  m.impl("exact_solve", &exact_solve);
  m.impl("lm_solve", &lm_solve);
  m.impl("net_jacobian", &net_jacobian);
}
#endif
