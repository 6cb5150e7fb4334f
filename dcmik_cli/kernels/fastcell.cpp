// One step of a gated layer (dcm or peephole lstm), forward and backward, for dcmik_cli/model.py.
//
// The contract is model.py's: the same feature-major buffers (batch ``N`` innermost), the same
// equations and the same results as its pure-torch step functions (``_gated_step_into``,
// ``_gated_step_grad``; tested against them). What this file adds is speed: the step's
// elementwise work and the peephole / gate-link terms are a few loops over contiguous memory
// instead of ~15 separate torch operators, each with its own dispatch and its own pass over memory.
// sigmoid and tanh stay ATen's (vectorised) kernels.
//
// Layouts (B blocks, C cells, G = 3B + C·B preactivation rows [ι (B) | φ (B) | ω (B) | cells (C·B)]):
//   a        (G, N)             preactivations W x_t + b; the forward adds the link terms in place
//   z        (C+3, B, N)        [s_t (C) | ι_t | φ_t | ω_t]
//   cs       (2, C, B, N)       [tanh(cell input)_t (C) | s_{t-1} (C)]
//   tau, h   (C, B, N)          tanh(s_t), h_t = ω_t tanh(s_t) (unit c·B + b)
//   P        (3, C, B)          peepholes of [ι, φ, ω];  V (3, 3, B) gate links v[i, j] (j -> i), or empty
// Backward with K output seeds sharing one forward: dh (C·B, K, N), dz (kr, B, K, N) the gradient
// reaching z_t from step t+1 (kr = C+3 with links, C without), da (G, K, N), dzp (kr, B, K, N).
// Forward mode with A tangent directions: da (G, A, N) the tangents of the preactivations, dzp
// (C+3 or C, B, Ap, N) those of z_{t-1} for the first Ap <= A directions (the others enter at this
// step), dz (C+3, B, A, N) and dh (C·B, A, N) out.
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include "gated_kernels.h"

namespace {

template <typename T>
void links_prev(T* a, const T* zp, const T* P, const T* V, int64_t B, int64_t C, int64_t N) {
  for (int64_t b = 0; b < B; ++b)
    add_links_of_prev<T>(a + b * N, a + (B + b) * N, a + (2 * B + b) * N, zp + b * N, B * N, P, V, B, C, b, N);
}

template <typename T>
void cell_state(T* __restrict a, T* __restrict z, T* __restrict cs, const T* __restrict zp, const T* __restrict P,
                const T* __restrict V, int64_t B, int64_t C, int64_t N) {
  // s_t = ι c + φ s_{t-1}; ω's preactivation gains p_ω·s_t (+ v_ωι ι_t + v_ωφ φ_t)
  for (int64_t b = 0; b < B; ++b) {
    const T* __restrict gi = z + ((C + 0) * B + b) * N;
    const T* __restrict gf = z + ((C + 1) * B + b) * N;
    T* __restrict ao = a + (2 * B + b) * N;
    for (int64_t c = 0; c < C; ++c) {
      const T* __restrict cin = cs + (c * B + b) * N;
      T* __restrict sp = cs + ((C + c) * B + b) * N;
      T* __restrict s = z + (c * B + b) * N;
      const T po = P[(2 * C + c) * B + b];
      if (zp) {
        const T* __restrict s_prev = zp + (c * B + b) * N;
        for (int64_t n = 0; n < N; ++n) {
          sp[n] = s_prev[n];
          s[n] = gi[n] * cin[n] + gf[n] * s_prev[n];
          ao[n] += po * s[n];
        }
      } else {
        for (int64_t n = 0; n < N; ++n) {
          sp[n] = T(0);
          s[n] = gi[n] * cin[n];
          ao[n] += po * s[n];
        }
      }
    }
    if (V) {
      const T vi = V[6 * B + b], vf = V[7 * B + b];
      for (int64_t n = 0; n < N; ++n) ao[n] += vi * gi[n] + vf * gf[n];
    }
  }
}

void step_forward(at::Tensor a, const std::optional<at::Tensor>& zp, at::Tensor z, at::Tensor cs, at::Tensor tau,
                  at::Tensor h, const at::Tensor& P, const std::optional<at::Tensor>& V) {
  const int64_t C = P.size(1), B = P.size(2), N = a.size(1);
  TORCH_CHECK(a.is_contiguous() && z.is_contiguous() && cs.is_contiguous() && tau.is_contiguous() &&
                  h.is_contiguous() && P.is_contiguous(),
              "fastcell: buffers must be contiguous");
  AT_DISPATCH_FLOATING_TYPES(a.scalar_type(), "dcmik_step_forward", [&] {
    using T = scalar_t;
    T* A = a.data_ptr<T>();
    T* Z = z.data_ptr<T>();
    T* CS = cs.data_ptr<T>();
    const T* ZP = zp ? zp->data_ptr<T>() : nullptr;
    const T* Pp = P.data_ptr<T>();
    const T* Vp = V ? V->data_ptr<T>() : nullptr;
    if (ZP) links_prev<T>(A, ZP, Pp, Vp, B, C, N);
    at::Tensor zf = z.view({C + 3, B * N}), af = a.view({-1, N});
    at::Tensor gif = zf.narrow(0, C, 2).view({2 * B, N}), cin = cs.view({2 * C * B, N}).narrow(0, 0, C * B);
    at::sigmoid_out(gif, af.narrow(0, 0, 2 * B));  // ι, φ
    at::tanh_out(cin, af.narrow(0, 3 * B, C * B));  // cell inputs
    cell_state<T>(A, Z, CS, ZP, Pp, Vp, B, C, N);
    at::Tensor go = zf.narrow(0, C + 2, 1).view({B, N}), tf = tau.view({C * B, N});
    at::sigmoid_out(go, af.narrow(0, 2 * B, B));  // ω
    at::tanh_out(tf, zf.narrow(0, 0, C).view({C * B, N}));
    const T* G = Z + (C + 2) * B * N;
    const T* TAU = tau.data_ptr<T>();
    T* H = h.data_ptr<T>();
    for (int64_t c = 0; c < C; ++c)
      for (int64_t b = 0; b < B; ++b) {
        const T* __restrict o = G + b * N;
        const T* __restrict t = TAU + (c * B + b) * N;
        T* __restrict out = H + (c * B + b) * N;
        for (int64_t n = 0; n < N; ++n) out[n] = o[n] * t[n];
      }
  });
}

template <typename T>
void backward_block(const T* __restrict dh, const T* __restrict dz, const T* __restrict Z, const T* __restrict CS,
                    const T* __restrict TAU, const T* __restrict P, const T* __restrict V, T* __restrict da,
                    T* __restrict dzp, int64_t B, int64_t C, int64_t K, int64_t N, int64_t b, int64_t k,
                    T* __restrict w_o, T* __restrict w_i, T* __restrict w_f) {
  const bool links = V != nullptr;
  const int64_t KN = K * N;
  auto row = [&](int64_t r) { return (r * B + b) * KN + k * N; };  // (rows, B, K, N) tensors
  auto srow = [&](int64_t r) { return (r * B + b) * N; };           // (rows, B, N) states
  const T* __restrict zi = Z + srow(C);
  const T* __restrict zf = Z + srow(C + 1);
  const T* __restrict zo = Z + srow(C + 2);
  // do: through h = ω τ, and (links) what step t+1 sends to ω_t; then σ'
  for (int64_t n = 0; n < N; ++n) w_o[n] = (links && dz) ? dz[row(C + 2) + n] : T(0);
  for (int64_t c = 0; c < C; ++c) {
    const T* __restrict g = dh + row(c);
    const T* __restrict t = TAU + srow(c);
    for (int64_t n = 0; n < N; ++n) w_o[n] += g[n] * t[n];
  }
  T* __restrict dao = da + (2 * B + b) * KN + k * N;
  for (int64_t n = 0; n < N; ++n) {
    const T o = zo[n];
    w_o[n] *= o * (T(1) - o);
    dao[n] = w_o[n];
  }
  // ι_t, φ_t are read by ω_t's links and by step t+1
  const T vi = links ? V[6 * B + b] : T(0), vf = links ? V[7 * B + b] : T(0);
  for (int64_t n = 0; n < N; ++n) {
    w_i[n] = links ? vi * w_o[n] + (dz ? dz[row(C) + n] : T(0)) : T(0);
    w_f[n] = links ? vf * w_o[n] + (dz ? dz[row(C + 1) + n] : T(0)) : T(0);
  }
  for (int64_t c = 0; c < C; ++c) {
    const T po = P[(2 * C + c) * B + b];
    const T* __restrict g = dh + row(c);
    const T* __restrict t = TAU + srow(c);
    const T* __restrict cin = CS + srow(c);
    const T* __restrict sp = CS + srow(C + c);
    const T* __restrict dzs = dz ? dz + row(c) : nullptr;
    T* __restrict dac = da + ((3 + c) * B + b) * KN + k * N;
    T* __restrict dps = dzp ? dzp + row(c) : nullptr;
    for (int64_t n = 0; n < N; ++n) {
      const T tn = t[n], cn = cin[n];
      T ds = po * w_o[n] + g[n] * zo[n] * (T(1) - tn * tn);
      if (dzs) ds += dzs[n];
      w_i[n] += ds * cn;
      w_f[n] += ds * sp[n];
      dac[n] = ds * zi[n] * (T(1) - cn * cn);
      if (dps) dps[n] = ds * zf[n];  // s_{t-1} -> s_t through φ_t
    }
  }
  T* __restrict dai = da + b * KN + k * N;
  T* __restrict daf = da + (B + b) * KN + k * N;
  for (int64_t n = 0; n < N; ++n) {
    dai[n] = w_i[n] * zi[n] * (T(1) - zi[n]);
    daf[n] = w_f[n] * zf[n] * (T(1) - zf[n]);
  }
  if (!dzp) return;
  // what reaches z_{t-1}: the peepholes and gate links of this step's ι, φ (and ω)
  for (int64_t c = 0; c < C; ++c) {
    const T pi = P[c * B + b], pf = P[(C + c) * B + b];
    T* __restrict d = dzp + row(c);
    for (int64_t n = 0; n < N; ++n) d[n] += pi * dai[n] + pf * daf[n];
  }
  if (links)
    for (int64_t j = 0; j < 3; ++j) {
      const T a_ = V[j * B + b], f_ = V[(3 + j) * B + b], o_ = j == 2 ? V[8 * B + b] : T(0);
      T* __restrict d = dzp + row(C + j);
      for (int64_t n = 0; n < N; ++n) d[n] = a_ * dai[n] + f_ * daf[n] + o_ * dao[n];
    }
}

void step_backward(const at::Tensor& dh, const std::optional<at::Tensor>& dz, const at::Tensor& z, const at::Tensor& cs,
                   const at::Tensor& tau, const at::Tensor& P, const std::optional<at::Tensor>& V, at::Tensor da,
                   const std::optional<at::Tensor>& dzp) {
  const int64_t C = P.size(1), B = P.size(2), K = da.size(1), N = da.size(2);
  TORCH_CHECK(dh.is_contiguous() && da.is_contiguous() && z.is_contiguous() && cs.is_contiguous() &&
                  tau.is_contiguous() && (!dz || dz->is_contiguous()) && (!dzp || dzp->is_contiguous()),
              "fastcell: buffers must be contiguous");
  AT_DISPATCH_FLOATING_TYPES(da.scalar_type(), "dcmik_step_backward", [&] {
    using T = scalar_t;
    std::vector<T> work(3 * N);
    const T* Vp = V ? V->data_ptr<T>() : nullptr;
    for (int64_t b = 0; b < B; ++b)
      for (int64_t k = 0; k < K; ++k)
        backward_block<T>(dh.data_ptr<T>(), dz ? dz->data_ptr<T>() : nullptr, z.data_ptr<T>(), cs.data_ptr<T>(),
                          tau.data_ptr<T>(), P.data_ptr<T>(), Vp, da.data_ptr<T>(), dzp ? dzp->data_ptr<T>() : nullptr,
                          B, C, K, N, b, k, work.data(), work.data() + N, work.data() + 2 * N);
  });
}

void step_tangent(const at::Tensor& da, const std::optional<at::Tensor>& dzp, const at::Tensor& z, const at::Tensor& cs,
                  const at::Tensor& tau, const at::Tensor& P, const std::optional<at::Tensor>& V, at::Tensor dz,
                  at::Tensor dh) {
  const int64_t C = P.size(1), B = P.size(2), A = da.size(1), N = da.size(2);
  const int64_t Ap = dzp ? dzp->size(2) : 0;
  TORCH_CHECK(da.is_contiguous() && z.is_contiguous() && cs.is_contiguous() && tau.is_contiguous() &&
                  dz.is_contiguous() && dh.is_contiguous() && (!dzp || dzp->is_contiguous()),
              "fastcell: buffers must be contiguous");
  AT_DISPATCH_FLOATING_TYPES(da.scalar_type(), "dcmik_step_tangent", [&] {
    using T = scalar_t;
    const T* Vp = V ? V->data_ptr<T>() : nullptr;
    for (int64_t b = 0; b < B; ++b)
      for (int64_t a = 0; a < A; ++a)
        tangent_block<T>(da.data_ptr<T>(), dzp ? dzp->data_ptr<T>() : nullptr, z.data_ptr<T>(), cs.data_ptr<T>(),
                         tau.data_ptr<T>(), P.data_ptr<T>(), Vp, dz.data_ptr<T>(), dh.data_ptr<T>(), B, C, A, Ap, N, b,
                         a);
  });
}

// The whole two-layer network's pose and forward-mode Jacobian in one call: fused.py's gated_forward
// (save=True) followed by gated_tangents, the same operators in the same order (so the same bits),
// without the ~60 Python dispatches per call between them (a small batch's cost). u (N, T, w)
// normalised step inputs, inv_std (w,); returns y (N, 9) normalised and dY (9, T·w, N).
std::vector<at::Tensor> gated_jacobian(const at::Tensor& u, const at::Tensor& W1, const at::Tensor& b1,
                                       const at::Tensor& P1, const std::optional<at::Tensor>& V1, const at::Tensor& W2,
                                       const at::Tensor& b2, const at::Tensor& P2, const std::optional<at::Tensor>& V2,
                                       const at::Tensor& Wo, const at::Tensor& bo, const at::Tensor& inv_std) {
  TORCH_CHECK(u.dim() == 3, "fastcell: u must be (N, T, w)");
  const int64_t N = u.size(0), T = u.size(1), w = u.size(2);
  const int64_t C = P1.size(1), B = P1.size(2), H = B * C, G = W1.size(1);
  const auto opt = u.options();
  at::Tensor Z[2], CS[2], TAU[2], HH[2];
  for (int l = 0; l < 2; ++l) {
    Z[l] = at::empty({T, C + 3, B, 1, N}, opt);
    CS[l] = at::empty({T, 2, C, B, 1, N}, opt);
    TAU[l] = at::empty({T, C, B, 1, N}, opt);
    HH[l] = at::empty({T, H, N}, opt);
  }
  // layer 1's step-input part and bias for every step in one batched matmul: (T, G, N)
  at::Tensor base1 = at::baddbmm(b1.view({1, -1, 1}), W1.narrow(0, 0, w).t().expand({T, -1, -1}), u.permute({1, 2, 0}));
  at::Tensor W1h_t = W1.narrow(0, w, W1.size(0) - w).t(), W2_t = W2.t(), b2c = b2.view({-1, 1});
  for (int64_t t = 0; t < T; ++t) {
    at::Tensor a1 = t == 0 ? base1[t] : at::addmm(base1[t], W1h_t, HH[1][t - 1]);
    step_forward(a1, t ? std::optional<at::Tensor>(Z[0][t - 1]) : std::nullopt, Z[0][t], CS[0][t], TAU[0][t], HH[0][t],
                 P1, V1);
    at::Tensor a2 = at::addmm(b2c, W2_t, HH[0][t]);
    step_forward(a2, t ? std::optional<at::Tensor>(Z[1][t - 1]) : std::nullopt, Z[1][t], CS[1][t], TAU[1][t], HH[1][t],
                 P2, V2);
  }
  at::Tensor y = at::addmm(bo.view({-1, 1}), Wo, HH[1][T - 1]).t();
  // forward mode: direction j (joint value j) enters at its step; step t carries (t+1)·w directions
  at::Tensor fresh = (W1.narrow(0, 0, w) * inv_std.unsqueeze(1)).t().unsqueeze(2).expand({G, w, N});
  std::optional<at::Tensor> dz1, dz2;
  at::Tensor dh2;
  for (int64_t t = 0; t < T; ++t) {
    at::Tensor da1;
    if (t == 0) {
      da1 = fresh.contiguous();
    } else {
      const int64_t Ap = dh2.size(1);
      da1 = at::cat({at::matmul(W1h_t, dh2.view({-1, Ap * N})).view({G, Ap, N}), fresh}, 1);
    }
    const int64_t A = da1.size(1);
    at::Tensor dz = at::empty({C + 3, B, A, N}, opt), dh = at::empty({H, A, N}, opt);
    step_tangent(da1, dz1, Z[0][t], CS[0][t], TAU[0][t], P1, V1, dz, dh);
    dz1 = dz;
    at::Tensor da2 = at::matmul(W2_t, dh.view({-1, A * N})).view({G, A, N});
    at::Tensor dz_ = at::empty({C + 3, B, A, N}, opt), dh_ = at::empty({H, A, N}, opt);
    step_tangent(da2, dz2, Z[1][t], CS[1][t], TAU[1][t], P2, V2, dz_, dh_);
    dz2 = dz_;
    dh2 = dh_;
  }
  at::Tensor dY = at::matmul(Wo, dh2.view({dh2.size(0), -1})).view({9, -1, N});
  return {y, dY};
}

// The pool's forward pass (loop.py's start_pool): PoseModel.forward of the gated model `net` at the rows
// of q (N, dof) float64, (N, 9) float64 out (`out_mean` the model's buffer). fused.py's gated_forward in
// blocks of rows whose step buffers stay in the cache (step_forward's equations, the two layers' products
// one addmm each), no Python between.
constexpr int64_t FORWARD_BLOCK = 128;

// step_forward for N rows on plain buffers, the activations by `activate`
template <typename T>
__attribute__((noinline)) void step_rows(T* a, const T* zp, T* z, T* cs, T* tau, T* h, const T* P, const T* V,
                                         int64_t B, int64_t C, int64_t N) {
  if (zp) links_prev<T>(a, zp, P, V, B, C, N);
  activate<T>(a, z + C * B * N, 2 * B * N, true);  // ι, φ
  activate<T>(a + 3 * B * N, cs, C * B * N, false);  // cell inputs
  cell_state<T>(a, z, cs, zp, P, V, B, C, N);
  activate<T>(a + 2 * B * N, z + (C + 2) * B * N, B * N, true);  // ω
  activate<T>(z, tau, C * B * N, false);
  const T* o = z + (C + 2) * B * N;
  for (int64_t c = 0; c < C; ++c)
    for (int64_t b = 0; b < B; ++b)
      for (int64_t n = 0; n < N; ++n) h[(c * B + b) * N + n] = o[b * N + n] * tau[(c * B + b) * N + n];
}

template <typename T>
__attribute__((noinline)) void forward_block(const std::vector<at::Tensor>& net, const at::Tensor& out_mean,
                                             const at::Tensor& q, int64_t w, at::Tensor y) {
  const int64_t R = q.size(0), steps = q.size(1) / w, C = net[2].size(1), B = net[2].size(2), H = B * C;
  const int64_t G = 3 * B + H;
  const at::Tensor &W1 = net[0], &W2 = net[4];
  const T* P[2] = {net[2].data_ptr<T>(), net[6].data_ptr<T>()};
  const T* V[2] = {net[3].numel() ? net[3].data_ptr<T>() : nullptr, net[7].numel() ? net[7].data_ptr<T>() : nullptr};
  const at::Tensor b1 = net[1].view({G, 1}), b2 = net[5].view({G, 1}), W1t = W1.t(), W2t = W2.t();
  const auto opt = W1.options();
  // (steps, w, R): the normalised step inputs, each step's (w, R) the top of layer 1's input
  const at::Tensor u = ((q.to(W1.scalar_type()).view({R, steps, w}) - net[10]) / net[11]).permute({1, 2, 0});
  at::Tensor x1 = at::empty({w + H, R}, opt), a = at::empty({G, R}, opt), h1 = at::empty({H, R}, opt);
  at::Tensor zb = at::empty({2, 2, (C + 3) * B * R}, opt), cs = at::empty({2 * C * B * R}, opt);
  at::Tensor tau = at::empty({C * B * R}, opt);
  at::Tensor h2 = x1.narrow(0, w, H);  // layer 2's output: layer 1's input at the next step
  T *A = a.data_ptr<T>(), *CS = cs.data_ptr<T>(), *TAU = tau.data_ptr<T>();
  auto zs = [&](int l, int64_t t) { return zb.data_ptr<T>() + (l * 2 + t % 2) * (C + 3) * B * R; };
  for (int64_t t = 0; t < steps; ++t) {
    x1.narrow(0, 0, w).copy_(u[t]);
    if (t) at::addmm_out(a, b1, W1t, x1);
    else at::addmm_out(a, b1, W1t.narrow(1, 0, w), x1.narrow(0, 0, w));
    step_rows<T>(A, t ? zs(0, t - 1) : nullptr, zs(0, t), CS, TAU, h1.data_ptr<T>(), P[0], V[0], B, C, R);
    at::addmm_out(a, b2, W2t, h1);
    step_rows<T>(A, t ? zs(1, t - 1) : nullptr, zs(1, t), CS, TAU, h2.data_ptr<T>(), P[1], V[1], B, C, R);
  }
  // PoseModel.out, then the denormalisation, in the model's dtype; float64 out
  const at::Tensor yn = at::addmm(net[9], h2.t(), net[8].t());
  y.copy_(yn * net[12] + out_mean);
}

// (N, 9) float64: the gated model `net` ([W1, b1, P1, V1, W2, b2, P2, V2, Wo, bo, in_mean, in_std,
// out_std], fast_exact.model_tensors' list: V empty for the LSTM)'s poses at q (N, dof) (loop.py's start pool)
at::Tensor gated_forward_rows(const at::Tensor& q_in, at::TensorList net_in, const at::Tensor& out_mean_in) {
  TORCH_CHECK(net_in.size() == 13, "fastcell: a gated model is 13 tensors");
  const auto dt = net_in[0].scalar_type();
  TORCH_CHECK(dt == at::kFloat || dt == at::kDouble, "fastcell: a float model");
  std::vector<at::Tensor> net;
  for (const at::Tensor& x : net_in) {
    TORCH_CHECK(!x.numel() || (x.scalar_type() == dt && x.device().is_cpu()), "fastcell: model tensors");
    net.push_back(x.contiguous());
  }
  const at::Tensor q = q_in.to(at::kDouble).contiguous();
  const int64_t N = q.size(0), dof = q.size(1), w = net[10].numel();
  TORCH_CHECK(w > 0 && dof % w == 0 && net[0].size(1) == 3 * net[2].size(2) + net[2].size(1) * net[2].size(2),
              "fastcell: model shapes");
  const at::Tensor out_mean = out_mean_in.to(dt).contiguous();
  at::Tensor y = at::empty({N, 9}, q.options());
  const int64_t blocks = (N + FORWARD_BLOCK - 1) / FORWARD_BLOCK;
  at::parallel_for(0, blocks, 1, [&](int64_t k0, int64_t k1) {
    for (int64_t k = k0; k < k1; ++k) {
      const int64_t r0 = k * FORWARD_BLOCK, R = std::min(FORWARD_BLOCK, N - r0);
      if (dt == at::kFloat) forward_block<float>(net, out_mean, q.narrow(0, r0, R), w, y.narrow(0, r0, R));
      else forward_block<double>(net, out_mean, q.narrow(0, r0, R), w, y.narrow(0, r0, R));
    }
  });
  return y;
}

// The pool's ranking (starts.pool_starts): for each target z (N, 9), the indices of the `keep` poses of
// y (M, 9) nearest in Σ w (z − y)², nearest first, as its addmm (yy − 2 (z w)·yᵀ, the row constant Σ w z²
// left out) and topk, without the (N, M) distance matrix: each target scans y's columns, 4 at a time, and
// inserts into its short sorted list only what beats the list's last (ties: the earlier member first)
typedef double v4d __attribute__((vector_size(32), aligned(8), __may_alias__));

at::Tensor pool_rank(const at::Tensor& y_in, const at::Tensor& z_in, const at::Tensor& w_in, int64_t keep) {
  TORCH_CHECK(y_in.dim() == 2 && y_in.size(1) == 9 && z_in.dim() == 2 && z_in.size(1) == 9 && w_in.numel() == 9,
              "fastcell: pool_rank shapes");
  const at::Tensor yT = y_in.to(at::kDouble).t().contiguous(), z = z_in.to(at::kDouble).contiguous();
  const at::Tensor w = w_in.to(at::kDouble).contiguous();
  const int64_t M = yT.size(1), N = z.size(0);
  keep = std::max<int64_t>(0, std::min(keep, M));
  const double *Y = yT.data_ptr<double>(), *Z = z.data_ptr<double>(), *Wt = w.data_ptr<double>();
  std::vector<double> yy(M, 0.0);
  for (int64_t k = 0; k < 9; ++k)
    for (int64_t m = 0; m < M; ++m) yy[m] += Wt[k] * Y[k * M + m] * Y[k * M + m];
  at::Tensor out = at::empty({N, keep}, z.options().dtype(at::kLong));
  int64_t* O = out.data_ptr<int64_t>();
  at::parallel_for(0, N, 16, [&](int64_t n0, int64_t n1) {
    std::vector<double> bd(keep + 1);
    std::vector<int64_t> bi(keep + 1);
    for (int64_t n = n0; n < n1; ++n) {
      double zw[9];
      for (int64_t k = 0; k < 9; ++k) zw[k] = Z[n * 9 + k] * Wt[k];
      int64_t filled = 0;
      double worst = std::numeric_limits<double>::infinity();  // the list's last, once it is full
      auto offer = [&](double v, int64_t m) {
        // NaN (inf − inf of overflowed products) ranks last, as in topk; left as it is, it stopped every
        // later member from moving past it in the list, and as the list's last it closed the list
        if (v != v) v = std::numeric_limits<double>::infinity();
        if (keep == 0 || !(v < worst || filled < keep)) return;
        int64_t j = filled < keep ? filled++ : keep - 1;
        for (; j > 0 && v < bd[j - 1]; --j) bd[j] = bd[j - 1], bi[j] = bi[j - 1];
        bd[j] = v, bi[j] = m;
        if (filled == keep) worst = bd[keep - 1];
      };
      int64_t m = 0;
      for (; m + 4 <= M; m += 4) {  // 4 members at a time, their 9 products in registers
        v4d acc = {};
        for (int64_t k = 0; k < 9; ++k) acc += zw[k] * *reinterpret_cast<const v4d*>(Y + k * M + m);
        const v4d v = *reinterpret_cast<const v4d*>(&yy[m]) - 2.0 * acc;
        if (filled == keep && !(v[0] < worst || v[1] < worst || v[2] < worst || v[3] < worst)) continue;
        for (int l = 0; l < 4; ++l) offer(v[l], m + l);
      }
      for (; m < M; ++m) {
        double acc = 0.0;
        for (int64_t k = 0; k < 9; ++k) acc += zw[k] * Y[k * M + m];
        offer(yy[m] - 2.0 * acc, m);
      }
      std::copy(bi.begin(), bi.begin() + keep, O + n * keep);
    }
  });
  return out;
}

}  // namespace

TORCH_LIBRARY(dcmik_fastcell, m) {
  m.def("step_forward(Tensor(a!) a, Tensor? zp, Tensor(b!) z, Tensor(c!) cs, Tensor(d!) tau, Tensor(e!) h, Tensor P, Tensor? V) -> ()");
  m.def("step_tangent(Tensor da, Tensor? dzp, Tensor z, Tensor cs, Tensor tau, Tensor P, Tensor? V, Tensor(a!) dz, Tensor(b!) dh) -> ()");
  m.def("gated_jacobian(Tensor u, Tensor W1, Tensor b1, Tensor P1, Tensor? V1, Tensor W2, Tensor b2, Tensor P2, Tensor? V2, Tensor Wo, Tensor bo, Tensor inv_std) -> Tensor[]");
  m.def("gated_forward_rows(Tensor q, Tensor[] net, Tensor out_mean) -> Tensor");
  m.def("pool_rank(Tensor y, Tensor z, Tensor w, int keep) -> Tensor");
  m.def("step_backward(Tensor dh, Tensor? dz, Tensor z, Tensor cs, Tensor tau, Tensor P, Tensor? V, Tensor(a!) da, Tensor(b!)? dzp) -> ()");
}

TORCH_LIBRARY_IMPL(dcmik_fastcell, CPU, m) {
  m.impl("step_forward", &step_forward);
  m.impl("step_backward", &step_backward);
  m.impl("step_tangent", &step_tangent);
  m.impl("gated_jacobian", &gated_jacobian);
  m.impl("gated_forward_rows", &gated_forward_rows);
  m.impl("pool_rank", &pool_rank);
}
