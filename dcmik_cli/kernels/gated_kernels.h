// The gated cells' pure kernels that both compiled sources share: fastcell.cpp (the torch extension's step
// functions) and fastkin.cpp (GatedNet, lm's learned linearisation, in the torch extension and in the plain
// library without torch's headers). Plain loops on raw buffers, no ATen: the same code in every build, so
// the same flags give the same bits. Layouts as fastcell.cpp's header comment says.
#pragma once

#include <cmath>
#include <cstdint>

namespace {

template <typename T>
void add_links_of_prev(T* __restrict ai, T* __restrict af, T* __restrict ao, const T* __restrict prev, int64_t stride,
                       const T* __restrict P, const T* __restrict V, int64_t B, int64_t C, int64_t b, int64_t N) {
  // block b's ι, φ read s_{t-1} (peepholes) and, with links, all three gates of t-1; ω reads ω_{t-1}.
  // prev + r·stride is row r (of s (C), ι, φ, ω) of the previous step, for this block; the forward pass
  // adds to the preactivations, the tangent pass to their tangents
  for (int64_t c = 0; c < C; ++c) {
    const T pi = P[c * B + b], pf = P[(C + c) * B + b];
    const T* __restrict s = prev + c * stride;
    for (int64_t n = 0; n < N; ++n) {
      ai[n] += pi * s[n];
      af[n] += pf * s[n];
    }
  }
  if (!V) return;
  for (int64_t j = 0; j < 3; ++j) {
    const T vi = V[j * B + b], vf = V[(3 + j) * B + b];
    const T* __restrict g = prev + (C + j) * stride;
    for (int64_t n = 0; n < N; ++n) {
      ai[n] += vi * g[n];
      af[n] += vf * g[n];
    }
  }
  const T vo = V[8 * B + b];
  const T* __restrict g = prev + (C + 2) * stride;
  for (int64_t n = 0; n < N; ++n) ao[n] += vo * g[n];
}

template <typename T>
void tangent_block(const T* __restrict da, const T* __restrict dzp, const T* __restrict Z, const T* __restrict CS,
                   const T* __restrict TAU, const T* __restrict P, const T* __restrict V, T* __restrict dz,
                   T* __restrict dh, int64_t B, int64_t C, int64_t A, int64_t Ap, int64_t N, int64_t b, int64_t a) {
  const bool links = V != nullptr, prev = dzp != nullptr, carried = prev && a < Ap;
  const int64_t AN = A * N, ApN = Ap * N;
  auto row = [&](int64_t r) { return (r * B + b) * AN + a * N; };       // (rows, B, A, N)
  auto prow = [&](int64_t r) { return (r * B + b) * ApN + a * N; };     // (rows, B, Ap, N)
  auto srow = [&](int64_t r) { return (r * B + b) * N; };               // (rows, B, N)
  const T* __restrict zi = Z + srow(C);
  const T* __restrict zf = Z + srow(C + 1);
  const T* __restrict zo = Z + srow(C + 2);
  T* __restrict di = dz + row(C);
  T* __restrict df = dz + row(C + 1);
  T* __restrict dom = dz + row(C + 2);
  const T* __restrict dai = da + b * AN + a * N;
  const T* __restrict daf = da + (B + b) * AN + a * N;
  const T* __restrict dao = da + (2 * B + b) * AN + a * N;
  // dι, dφ: the input's tangent, and what z_{t-1}'s tangent brings through the peepholes and links
  for (int64_t n = 0; n < N; ++n) {
    di[n] = dai[n];
    df[n] = daf[n];
    dom[n] = dao[n];
  }
  if (carried) add_links_of_prev<T>(di, df, dom, dzp + prow(0), B * ApN, P, V, B, C, b, N);
  for (int64_t n = 0; n < N; ++n) {
    di[n] *= zi[n] * (T(1) - zi[n]);
    df[n] *= zf[n] * (T(1) - zf[n]);
  }
  // ds = ι (1 - c²) d(cell input) + dι c + dφ s_{t-1} + φ ds_{t-1}; ω's preactivation reads s_t
  for (int64_t c = 0; c < C; ++c) {
    const T po = P[(2 * C + c) * B + b];
    const T* __restrict dac = da + ((3 + c) * B + b) * AN + a * N;
    const T* __restrict cin = CS + srow(c);
    const T* __restrict sp = CS + srow(C + c);
    const T* __restrict dsp = carried ? dzp + prow(c) : nullptr;
    T* __restrict ds = dz + row(c);
    for (int64_t n = 0; n < N; ++n) {
      const T cn = cin[n];
      T v = dac[n] * zi[n] * (T(1) - cn * cn) + di[n] * cn;
      if (prev) v += df[n] * sp[n];
      if (dsp) v += zf[n] * dsp[n];
      ds[n] = v;
      dom[n] += po * v;
    }
  }
  if (links) {
    const T vi = V[6 * B + b], vf = V[7 * B + b];
    for (int64_t n = 0; n < N; ++n) dom[n] += vi * di[n] + vf * df[n];
  }
  for (int64_t n = 0; n < N; ++n) dom[n] *= zo[n] * (T(1) - zo[n]);
  for (int64_t c = 0; c < C; ++c) {
    const T* __restrict t = TAU + srow(c);
    const T* __restrict ds = dz + row(c);
    T* __restrict out = dh + row(c);
    for (int64_t n = 0; n < N; ++n) out[n] = dom[n] * t[n] + zo[n] * (T(1) - t[n] * t[n]) * ds[n];
  }
}

// y = tanh(k x) (k = 1) or its sigmoid (k = 1/2: σ(x) = (1 + tanh(x/2)) / 2) over n values; float32 as one
// vectorisable loop of Eigen's 13/6 rational fit on x clamped to ±7.9053 (within 6 ulp of tanh, 3.4e-7),
// float64 through libm (σ as 1 / (1 + exp(-x))).
template <typename T>
__attribute__((noinline)) void activate(const T* __restrict x, T* __restrict y, int64_t n, bool sigmoid) {
  if constexpr (sizeof(T) == 8) {
    for (int64_t i = 0; i < n; ++i) y[i] = sigmoid ? T(1) / (T(1) + std::exp(-x[i])) : std::tanh(x[i]);
  } else {  // in explicit 8-lane vectors (GCC did not vectorise the scalar loop), the tail through a copy
    typedef float v8 __attribute__((vector_size(32), aligned(4), __may_alias__));
    const float k = sigmoid ? 0.5f : 1.0f, lim = 7.90531110763549805f;
    auto one = [&](v8 v) -> v8 {
      v = k * v;
      v = v < -lim ? -lim : v;
      v = v > lim ? lim : v;
      const v8 x2 = v * v;
      v8 p = x2 * -2.76076847742355e-16f + 2.00018790482477e-13f;
      p = p * x2 + -8.60467152213735e-11f;
      p = p * x2 + 5.12229709037114e-08f;
      p = p * x2 + 1.48572235717979e-05f;
      p = p * x2 + 6.37261928875436e-04f;
      p = p * x2 + 4.89352455891786e-03f;
      v8 q = x2 * 1.19825839466702e-06f + 1.18534705686654e-04f;
      q = q * x2 + 2.26843463243900e-03f;
      q = q * x2 + 4.89352518554385e-03f;
      const v8 t = v * p / q;
      return sigmoid ? 0.5f + 0.5f * t : t;
    };
    int64_t i = 0;
    for (; i + 8 <= n; i += 8) *reinterpret_cast<v8*>(y + i) = one(*reinterpret_cast<const v8*>(x + i));
    if (i < n) {
      v8 tail = {};
      for (int64_t j = i; j < n; ++j) tail[j - i] = x[j];
      tail = one(tail);
      for (int64_t j = i; j < n; ++j) y[j] = tail[j - i];
    }
  }
}

}  // namespace
