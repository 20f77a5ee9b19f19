// CPU implementation. The GEMMs go through OpenBLAS's sgemm -- the scipy-openblas32 wheel, loaded at run time
// (cpu_blas_load) and kept single-threaded -- while OpenMP splits every GEMM into column chunks of ~512
// outputs. Each thread computes its chunk (T rows x nc columns, ~600 KB: in L2) and runs the epilogue on it
// at once, so no GEMM output is written out and read back:
//   h1 = round(gelu(z w1^T + b1))                 chunk of (T, H)
//   h2 = round(h1 w2^T + b2)                      chunk of (T, H)
//   r  = round(round(sigmoid(z wg^T + bg)) * (h2 wp^T + bp))   both GEMMs on the same chunk of (T, d): g is
//                                                              never stored
//   out[p] = round(patch_embeds[p] + (r wu^T + bu)[token, slot])  scatter from the chunk: u is never stored
// round() is the contract's rounding to the I/O dtype (identity for fp32). bf16 weights, and int8 weights times
// their row scales, are widened to fp32 per (chunk, 512-wide k block) just before OpenBLAS reads them.
// Elementwise math is branch-free so the compiler vectorises it; erf is the Abramowitz-Stegun 7.1.26 form
// PyTorch's vectorised CPU GELU uses.
#include <dlfcn.h>
#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <mutex>
#include <stdexcept>
#include <type_traits>
#include <vector>

#include "fastmath.h"
#include "reasoner.h"

namespace {

// ---- OpenBLAS, resolved at run time ------------------------------------------------------------------------
using sgemm_t = void (*)(int order, int transa, int transb, int M, int N, int K, float alpha, const float *A,
                         int lda, const float *B, int ldb, float beta, float *C, int ldc);
using set_threads_t = void (*)(int);
using config_t = char *(*)();
constexpr int kRowMajor = 101, kNoTrans = 111, kTrans = 112;  // CBLAS enums
sgemm_t g_sgemm = nullptr;
config_t g_config = nullptr;
std::mutex g_load;

using bf16 = uint16_t;

inline float to_f32(float x) { return x; }
inline float to_f32(bf16 x) { return bits_f(uint32_t(x) << 16); }
inline float to_f32(int8_t x) { return float(x); }
// Round to nearest even bf16, as bits in the high half; NaN stays a (quiet) NaN.
inline uint32_t bf16_hi(float v) {
  const uint32_t u = f_bits(v);
  const uint32_t r = (u + 0x7fffu + ((u >> 16) & 1u)) & 0xffff0000u;
  return (u & 0x7fffffffu) > 0x7f800000u ? ((u | 0x00400000u) & 0xffff0000u) : r;
}
template <class W> inline float round_io(float v) { return v; }
template <> inline float round_io<bf16>(float v) { return bits_f(bf16_hi(v)); }
inline void store(float *o, float v) { *o = v; }
inline void store(bf16 *o, float v) { *o = bf16(bf16_hi(v) >> 16); }

inline float erf_f(float x) {  // Abramowitz-Stegun 7.1.26, |error| <= 1.5e-7
  const float a = std::fabs(x), t = 1.0f / (1.0f + 0.3275911f * a);
  const float poly = ((((1.061405429f * t - 1.453152027f) * t + 1.421413741f) * t - 0.284496736f) * t +
                      0.254829592f) * t;
  return std::copysign(1.0f - poly * exp_f(-a * a), x);
}
inline float gelu(float x) { return 0.5f * x * (1.0f + erf_f(x * 0.70710678118654752f)); }
inline float sigmoid(float x) { return 1.0f / (1.0f + exp_f(-x)); }

inline int64_t cdiv(int64_t a, int64_t b) { return (a + b - 1) / b; }

// Column chunks of an N-wide GEMM output: about 512 wide (a multiple of 16), a multiple of 4 of them (so 1, 2
// and 4 threads get equal shares). They depend on N only, so the result does not depend on the thread count.
struct Chunks {
  int64_t width, count;
};
Chunks chunks(int64_t N) {
  const int64_t want = cdiv(std::max<int64_t>(1, cdiv(N, 512)), 4) * 4;
  const int64_t width = std::max<int64_t>(16, cdiv(cdiv(N, want), 16) * 16);  // N = 0 (no_mlp's H): 0 chunks
  return {width, cdiv(N, width)};
}

constexpr int64_t KB = 512;  // k block for widening bf16/int8 weights: nc x KB fp32 = 1 MiB at most

// C (M, nc) = A (M, K; row stride lda) . B[n0 : n0+nc, :]^T with B (N, K) of W; int8 B: row n times scale[n].
// `wide`: nc x KB scratch.
template <class W>
void product(int64_t M, int64_t K, const float *A, int64_t lda, const W *B, const float *scale, int64_t n0,
             int64_t nc, float *C, float *wide) {
  if constexpr (std::is_same_v<W, float>) {
    (void)wide, (void)scale;
    g_sgemm(kRowMajor, kNoTrans, kTrans, int(M), int(nc), int(K), 1.0f, A, int(lda), B + n0 * K, int(K), 0.0f, C,
            int(nc));
  } else {
    for (int64_t k0 = 0; k0 < K; k0 += KB) {
      const int64_t kb = std::min(KB, K - k0);
      for (int64_t j = 0; j < nc; ++j) {
        const W *src = B + (n0 + j) * K + k0;
        float *dst = wide + j * kb;
        const float s = scale ? scale[n0 + j] : 1.0f;
#pragma omp simd
        for (int64_t k = 0; k < kb; ++k) dst[k] = to_f32(src[k]) * s;
      }
      g_sgemm(kRowMajor, kNoTrans, kTrans, int(M), int(nc), int(kb), 1.0f, A + k0, int(lda), wide, int(kb),
              k0 == 0 ? 0.0f : 1.0f, C, int(nc));
    }
  }
}

// W: the matrices' storage (float, bf16 or int8_t); IO: every other array's (float or bf16).
template <class W, class IO>
void forward(const ReasonerWeights &p, const ReasonerInputs &in, int nt) {
  const int64_t T = in.T, d = p.d, H = p.H, V = in.V, n = p.nV / in.V, nV = p.nV, P = in.P;
  const auto w = [](const void *ptr) { return static_cast<const W *>(ptr); };
  const auto io = [](const void *ptr) { return static_cast<const IO *>(ptr); };

  // z as fp32 (read in place when it already is).
  std::vector<float> zbuf;
  const float *zf = nullptr;
  if constexpr (std::is_same_v<IO, float>) {
    zf = static_cast<const float *>(in.z);
  } else {
    zbuf.resize(size_t(T * d));
    const IO *z = io(in.z);
    for (int64_t i = 0; i < T * d; ++i) zbuf[i] = to_f32(z[i]);
    zf = zbuf.data();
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
    for (int64_t i = 0; i < P; ++i) order[size_t(fill[idx(in.patch_token, i) * n + idx(in.patch_slot, i)]++)] = i;
  }

  std::vector<float> h1, h2, r;
  if (!p.no_mlp) h1.resize(size_t(T * H)), h2.resize(size_t(T * H)), r.resize(size_t(T * d));
  const float *rin = p.no_mlp ? zf : r.data();
  const Chunks cH = chunks(H), cd = chunks(d), cu = chunks(nV);
  const int64_t maxw = std::max({p.no_mlp ? int64_t(0) : std::max(cH.width, cd.width), cu.width});
  const IO *pe = io(in.patch_embeds);
  IO *out = static_cast<IO *>(in.out);

#pragma omp parallel num_threads(nt)
  {
    std::vector<float> c1(size_t(T * maxw)), c2(p.no_mlp ? 0 : size_t(T * cd.width));
    std::vector<float> wide(std::is_same_v<W, float> ? 0 : size_t(maxw * KB));
    if (!p.no_mlp) {
#pragma omp for schedule(static)
      for (int64_t c = 0; c < cH.count; ++c) {  // h1 = round(gelu(z w1^T + b1))
        const int64_t n0 = c * cH.width, nc = std::min(cH.width, H - n0);
        product(T, d, zf, d, w(p.w1), p.s1, n0, nc, c1.data(), wide.data());
        const IO *b = io(p.b1) + n0;
        for (int64_t i = 0; i < T; ++i) {
          const float *src = c1.data() + i * nc;
          float *dst = h1.data() + i * H + n0;
#pragma omp simd
          for (int64_t j = 0; j < nc; ++j) dst[j] = round_io<IO>(gelu(src[j] + to_f32(b[j])));
        }
      }
#pragma omp for schedule(static)
      for (int64_t c = 0; c < cH.count; ++c) {  // h2 = round(h1 w2^T + b2)
        const int64_t n0 = c * cH.width, nc = std::min(cH.width, H - n0);
        product(T, H, h1.data(), H, w(p.w2), p.s2, n0, nc, c1.data(), wide.data());
        const IO *b = io(p.b2) + n0;
        for (int64_t i = 0; i < T; ++i) {
          const float *src = c1.data() + i * nc;
          float *dst = h2.data() + i * H + n0;
#pragma omp simd
          for (int64_t j = 0; j < nc; ++j) dst[j] = round_io<IO>(src[j] + to_f32(b[j]));
        }
      }
#pragma omp for schedule(static)
      for (int64_t c = 0; c < cd.count; ++c) {  // r = round(round(sigmoid(z wg^T + bg)) * (h2 wp^T + bp))
        const int64_t n0 = c * cd.width, nc = std::min(cd.width, d - n0);
        product(T, d, zf, d, w(p.wg), p.sg, n0, nc, c1.data(), wide.data());
        product(T, H, h2.data(), H, w(p.wp), p.sp, n0, nc, c2.data(), wide.data());
        const IO *bg = io(p.bg) + n0, *bp = io(p.bp) + n0;
        for (int64_t i = 0; i < T; ++i) {
          const float *gs = c1.data() + i * nc, *ms = c2.data() + i * nc;
          float *dst = r.data() + i * d + n0;
#pragma omp simd
          for (int64_t j = 0; j < nc; ++j)
            dst[j] = round_io<IO>(round_io<IO>(sigmoid(gs[j] + to_f32(bg[j]))) * (ms[j] + to_f32(bp[j])));
        }
      }
    }
#pragma omp for schedule(static)
    for (int64_t c = 0; c < cu.count; ++c) {  // out[p] = round(pe[p] + (r wu^T + bu)[token, slot])
      const int64_t n0 = c * cu.width, nc = std::min(cu.width, nV - n0);
      product(T, d, rin, d, w(p.wu), p.su, n0, nc, c1.data(), wide.data());
      const IO *bu = io(p.bu) + n0;
      for (int64_t i = 0; i < T; ++i) {
        const float *u = c1.data() + i * nc;
        for (int64_t j = 0; j < nc;) {  // a run of columns inside one slot: (slot, c .. c + len)
          const int64_t col = n0 + j, q = i * n + col / V, c0 = col % V, len = std::min(nc - j, V - c0);
          for (int64_t s = start[q]; s < start[q + 1]; ++s) {
            const int64_t off = order[s] * V + c0;
            const IO *src = pe + off;
            IO *dst = out + off;
#pragma omp simd
            for (int64_t jj = 0; jj < len; ++jj) store(dst + jj, to_f32(src[jj]) + (u[j + jj] + to_f32(bu[j + jj])));
          }
          j += len;
        }
      }
    }
  }
}

}  // namespace

std::string cpu_blas_load(const std::string &path) {
  std::lock_guard<std::mutex> lock(g_load);
  if (g_sgemm) return "";
  void *h = dlopen(path.c_str(), RTLD_NOW | RTLD_LOCAL);
  if (!h) return std::string("cannot load ") + path + ": " + dlerror();
  auto sgemm = reinterpret_cast<sgemm_t>(dlsym(h, "scipy_cblas_sgemm"));
  auto set_threads = reinterpret_cast<set_threads_t>(dlsym(h, "scipy_openblas_set_num_threads"));
  if (!sgemm || !set_threads) return path + " has no scipy_cblas_sgemm / scipy_openblas_set_num_threads";
  set_threads(1);  // parallelism is ours (OpenMP over output chunks); OpenBLAS runs inside each thread
  g_config = reinterpret_cast<config_t>(dlsym(h, "scipy_openblas_get_config"));
  g_sgemm = sgemm;
  return "";
}

bool cpu_blas_ready() { return g_sgemm != nullptr; }

std::string cpu_blas_config() { return g_config ? std::string(g_config()) : std::string(); }

void reasoner_forward_cpu(const ReasonerWeights &w, const ReasonerInputs &in, int num_threads) {
  if (!g_sgemm) throw std::runtime_error("edgevr._C: OpenBLAS is not loaded (the scipy-openblas32 package)");
  if (in.P == 0) return;
  const int nt = num_threads > 0 ? num_threads : omp_get_max_threads();
  if (w.dtype == DType::bf16) forward<bf16, bf16>(w, in, nt);
  else if (w.dtype == DType::i8w) forward<int8_t, float>(w, in, nt);
  else forward<float, float>(w, in, nt);
}
