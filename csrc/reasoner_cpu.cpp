// CPU implementation: cache-blocked fp32 GEMM (packed weight panels, register-blocked micro-kernel on
// compiler vector types), OpenMP over output tiles, fused epilogues (GELU, sigmoid gate, scatter-add).
// bf16 weights are widened to fp32 while packing; accumulation is fp32, stored activations are rounded to
// the I/O dtype (the contract in reasoner.h).
#include "reasoner.h"

#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <vector>

namespace {

// Register tile MR x NR = MR x (NV vectors of VL floats). GCC/Clang vector types: the compiler picks the
// instructions (AVX-512, AVX2, NEON, ...); no intrinsics.
#if defined(__AVX512F__)
constexpr int VL = 16, MR = 8;  // 8 x 2 zmm accumulators
#elif defined(__AVX__)
constexpr int VL = 8, MR = 6;   // 6 x 2 ymm
#else
constexpr int VL = 4, MR = 8;   // 8 x 2 q registers (NEON); 8 x 2 xmm spills a little on SSE
#endif
constexpr int NV = 2, NR = NV * VL;
typedef float vec __attribute__((vector_size(VL * 4), aligned(4)));  // aligned(4): unaligned loads/stores
constexpr int NC = 2 * NR;  // output columns per task
constexpr int KC = 256;     // packed block KC x NC fp32 = 64 KiB in L2; one KC x NR panel (32 KiB) in L1

using bf16 = uint16_t;

inline float to_f32(float x) { return x; }
inline float to_f32(bf16 x) {
  uint32_t u = uint32_t(x) << 16;
  float f;
  std::memcpy(&f, &u, 4);
  return f;
}
inline void store(float *o, float v) { *o = v; }
inline void store(bf16 *o, float v) {
  uint32_t u;
  std::memcpy(&u, &v, 4);
  if ((u & 0x7fffffffu) > 0x7f800000u) *o = bf16((u >> 16) | 0x40);  // quiet NaN
  else *o = bf16((u + 0x7fffu + ((u >> 16) & 1u)) >> 16);            // round to nearest even
}

inline int64_t cdiv(int64_t a, int64_t b) { return (a + b - 1) / b; }

// Weight rows [n0, n0+nc) x cols [k0, k0+kc) of B (N, K) -> NR-wide panels, bp[panel][k][NR], zero padded.
template <class W>
void pack_b(const W *B, int64_t K, int64_t n0, int nc, int64_t k0, int kc, float *bp) {
  for (int jp = 0; jp < nc; jp += NR) {
    const W *src[NR];
    for (int j = 0; j < NR; ++j) src[j] = B + (n0 + std::min(jp + j, nc - 1)) * K + k0;
    float *dst = bp + int64_t(jp) * kc;
    for (int k = 0; k < kc; ++k)
      for (int j = 0; j < NR; ++j) dst[k * NR + j] = jp + j < nc ? to_f32(src[j][k]) : 0.f;
  }
}

// c[MR x NR] (+)= a[MR rows] . bp[kc x NR]. Rows >= mr are duplicates of a valid row and not stored.
inline void micro(const float *const *a, const float *bp, int kc, float *c, int ldc, int mr, bool first) {
  vec acc[MR][NV] = {};
  for (int k = 0; k < kc; ++k) {
    const vec *b = reinterpret_cast<const vec *>(bp + k * NR);
    for (int i = 0; i < MR; ++i)
      for (int v = 0; v < NV; ++v) acc[i][v] += a[i][k] * b[v];
  }
  for (int i = 0; i < mr; ++i)
    for (int v = 0; v < NV; ++v) {
      vec *o = reinterpret_cast<vec *>(c + i * ldc + v * VL);
      *o = first ? acc[i][v] : *o + acc[i][v];
    }
}

// For each row and NC-wide column block: v = A (M, K) . B (N, K)^T + bias, then epi(row, col0, v, ncols).
template <class W, class Epi>
void gemm(int64_t M, int64_t N, int64_t K, const float *A, const W *B, const W *bias, int nt, Epi epi) {
  const int64_t nb = cdiv(N, NC);
  const int64_t mb_want = std::clamp<int64_t>(cdiv(4 * nt, nb), 1, cdiv(M, MR));  // split M only if N is narrow
  const int64_t mc = cdiv(cdiv(M, mb_want), MR) * MR;
  const int64_t mb = cdiv(M, mc);
#pragma omp parallel num_threads(nt)
  {
    std::vector<float> bp(size_t(KC) * NC), cbuf(size_t(mc) * NC);
#pragma omp for schedule(dynamic)
    for (int64_t task = 0; task < nb * mb; ++task) {
      const int64_t n0 = task / mb * NC, m0 = task % mb * mc;
      const int nc = int(std::min<int64_t>(NC, N - n0)), mcur = int(std::min(mc, M - m0));
      for (int64_t k0 = 0; k0 < K; k0 += KC) {
        const int kc = int(std::min<int64_t>(KC, K - k0));
        pack_b(B, K, n0, nc, k0, kc, bp.data());
        for (int jp = 0; jp < nc; jp += NR)  // one NR panel (KC x NR fp32 = 32 KiB) stays in L1 over all rows
          for (int i = 0; i < mcur; i += MR) {
            const float *a[MR];
            for (int r = 0; r < MR; ++r) a[r] = A + (m0 + std::min(i + r, mcur - 1)) * K + k0;
            micro(a, bp.data() + int64_t(jp) * kc, kc, cbuf.data() + i * NC + jp, NC, std::min(MR, mcur - i), k0 == 0);
          }
      }
      for (int i = 0; i < mcur; ++i) {
        float *v = cbuf.data() + i * NC;
        for (int j = 0; j < nc; ++j) v[j] += to_f32(bias[n0 + j]);
        epi(m0 + i, n0, v, nc);
      }
    }
  }
}

inline float gelu(float x) { return 0.5f * x * (1.f + std::erf(x * 0.70710678118654752f)); }
inline float sigmoid(float x) { return 1.f / (1.f + std::exp(-x)); }

// Rounds to the I/O dtype W, keeping fp32 storage (the contract: stored activations are W values).
template <class W> inline float round_io(float v) { return v; }
template <> inline float round_io<bf16>(float v) {
  bf16 b;
  store(&b, v);
  return to_f32(b);
}

template <class W>
void forward(const ReasonerWeights &p, const ReasonerInputs &in, int num_threads) {
  const int nt = num_threads > 0 ? num_threads : omp_get_max_threads();
  const int64_t T = in.T, d = p.d, H = p.H, V = in.V, n = p.nV / in.V, nV = p.nV, P = in.P;
  const auto w = [](const void *ptr) { return static_cast<const W *>(ptr); };

  std::vector<float> zf(size_t(T * d));
  const W *z = w(in.z);
#pragma omp parallel for num_threads(nt)
  for (int64_t i = 0; i < T * d; ++i) zf[i] = to_f32(z[i]);

  std::vector<float> h1, h2, g, r;
  const float *rin = zf.data();
  if (!p.no_mlp) {
    h1.resize(size_t(T * H));
    h2.resize(size_t(T * H));
    g.resize(size_t(T * d));
    r.resize(size_t(T * d));
    gemm(T, H, d, zf.data(), w(p.w1), w(p.b1), nt, [&](int64_t row, int64_t c0, const float *v, int nc) {
      for (int j = 0; j < nc; ++j) h1[row * H + c0 + j] = round_io<W>(gelu(v[j]));
    });
    gemm(T, H, H, h1.data(), w(p.w2), w(p.b2), nt, [&](int64_t row, int64_t c0, const float *v, int nc) {
      for (int j = 0; j < nc; ++j) h2[row * H + c0 + j] = round_io<W>(v[j]);
    });
    gemm(T, d, d, zf.data(), w(p.wg), w(p.bg), nt, [&](int64_t row, int64_t c0, const float *v, int nc) {
      for (int j = 0; j < nc; ++j) g[row * d + c0 + j] = round_io<W>(sigmoid(v[j]));
    });
    gemm(T, d, H, h2.data(), w(p.wp), w(p.bp), nt, [&](int64_t row, int64_t c0, const float *v, int nc) {
      for (int j = 0; j < nc; ++j) r[row * d + c0 + j] = round_io<W>(g[row * d + c0 + j] * v[j]);
    });
    rin = r.data();
  }

  // Inverse of the patch map: row q = token * n + slot of u -> the patches that take it (counting sort).
  const auto idx = [&](const void *a, int64_t i) {
    return in.idx64 ? static_cast<const int64_t *>(a)[i] : int64_t(static_cast<const int32_t *>(a)[i]);
  };
  std::vector<int64_t> start(static_cast<size_t>(T * n + 1), 0), order(static_cast<size_t>(P));
  for (int64_t i = 0; i < P; ++i) ++start[idx(in.patch_token, i) * n + idx(in.patch_slot, i) + 1];
  for (int64_t q = 0; q < T * n; ++q) start[q + 1] += start[q];
  {
    std::vector<int64_t> fill(start.begin(), start.end() - 1);
    for (int64_t i = 0; i < P; ++i) order[fill[idx(in.patch_token, i) * n + idx(in.patch_slot, i)]++] = i;
  }

  const W *pe = w(in.patch_embeds);
  W *out = static_cast<W *>(in.out);
  gemm(T, nV, d, rin, w(p.wu), w(p.bu), nt, [&](int64_t row, int64_t c0, const float *v, int nc) {
    for (int j = 0; j < nc;) {
      const int64_t col = c0 + j, q = row * n + col / V, c = col % V;
      const int len = int(std::min<int64_t>(nc - j, V - c));
      for (int64_t s = start[q]; s < start[q + 1]; ++s) {
        const int64_t off = order[s] * V + c;
        for (int jj = 0; jj < len; ++jj) store(out + off + jj, to_f32(pe[off + jj]) + v[j + jj]);
      }
      j += len;
    }
  });
}

}  // namespace

void reasoner_forward_cpu(const ReasonerWeights &w, const ReasonerInputs &in, int num_threads) {
  if (w.dtype == DType::bf16) forward<bf16>(w, in, num_threads);
  else forward<float>(w, in, num_threads);
}
