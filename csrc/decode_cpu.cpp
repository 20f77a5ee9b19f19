// The decode step's math on CPU (csrc/decode.h). At one token per row every stage is memory-bound: the step
// reads each weight matrix once, so the GEMVs stream 4 weight rows at a time against the rows of X (in L1) and
// split the output rows over the threads. One OpenMP region spans the whole step; the stages are worksharing
// loops with barriers between them, and the tiny per-row work (norms, residuals) runs on one thread.
#include <immintrin.h>
#include <omp.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

#include "decode.h"
#include "fastmath.h"

namespace {

// Four rows of W against one x: r[k] = W[k] . x over n. Two vectors per row per iteration (eight independent
// accumulator chains) keep enough loads in flight to stream the weights at the memory's read bandwidth.
#if defined(__AVX512F__)
#define EDGEVR_VEC 16
using vec = __m512;
inline vec vload(const float *p) { return _mm512_loadu_ps(p); }
inline vec vfma(vec a, vec b, vec c) { return _mm512_fmadd_ps(a, b, c); }
inline vec vzero() { return _mm512_setzero_ps(); }
inline float vsum(vec v) { return _mm512_reduce_add_ps(v); }
#elif defined(__AVX2__) && defined(__FMA__)
#define EDGEVR_VEC 8
using vec = __m256;
inline vec vload(const float *p) { return _mm256_loadu_ps(p); }
inline vec vfma(vec a, vec b, vec c) { return _mm256_fmadd_ps(a, b, c); }
inline vec vzero() { return _mm256_setzero_ps(); }
inline float vsum(vec v) {
  const __m128 s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
  const __m128 t = _mm_add_ps(s, _mm_movehl_ps(s, s));
  return _mm_cvtss_f32(_mm_add_ss(t, _mm_shuffle_ps(t, t, 1)));
}
#endif

void dot4(const float *__restrict w0, int64_t n, const float *__restrict x, float r[4]) {
  const float *w1 = w0 + n, *w2 = w1 + n, *w3 = w2 + n;
  int64_t i = 0;
  float s0 = 0.f, s1 = 0.f, s2 = 0.f, s3 = 0.f;
#ifdef EDGEVR_VEC
  constexpr int64_t V = EDGEVR_VEC;
  vec a0 = vzero(), a1 = vzero(), a2 = vzero(), a3 = vzero(), b0 = vzero(), b1 = vzero(), b2 = vzero(),
      b3 = vzero();
  for (; i + 2 * V <= n; i += 2 * V) {
    const vec x0 = vload(x + i), x1 = vload(x + i + V);
    a0 = vfma(vload(w0 + i), x0, a0), b0 = vfma(vload(w0 + i + V), x1, b0);
    a1 = vfma(vload(w1 + i), x0, a1), b1 = vfma(vload(w1 + i + V), x1, b1);
    a2 = vfma(vload(w2 + i), x0, a2), b2 = vfma(vload(w2 + i + V), x1, b2);
    a3 = vfma(vload(w3 + i), x0, a3), b3 = vfma(vload(w3 + i + V), x1, b3);
  }
  s0 = vsum(a0) + vsum(b0), s1 = vsum(a1) + vsum(b1), s2 = vsum(a2) + vsum(b2), s3 = vsum(a3) + vsum(b3);
#endif
  for (; i < n; ++i) {
    const float xi = x[i];
    s0 += w0[i] * xi, s1 += w1[i] * xi, s2 += w2[i] * xi, s3 += w3[i] * xi;
  }
  r[0] = s0, r[1] = s1, r[2] = s2, r[3] = s3;
}

// Y[b, r] = X[b] . W[r] + bias[r]: W (rows, n), X (B, n), Y (B, ldy). This thread's share of the rows, no barrier.
void gemv(const float *__restrict W, const float *__restrict bias, const float *__restrict X, int64_t B, int64_t n,
          int64_t rows, float *__restrict Y, int64_t ldy) {
  const int64_t blocks = (rows + 3) / 4;
#pragma omp for schedule(static) nowait
  for (int64_t blk = 0; blk < blocks; ++blk) {
    const int64_t r0 = blk * 4;
    if (r0 + 4 <= rows) {
      const char *nx = reinterpret_cast<const char *>(W + (r0 + 4) * n);
      for (int64_t o = 0, e = r0 + 8 <= rows ? 16 * n : 0; o < e; o += 64) __builtin_prefetch(nx + o, 0, 3);
      for (int64_t b = 0; b < B; ++b) {
        float r[4];
        dot4(W + r0 * n, n, X + b * n, r);
        for (int k = 0; k < 4; ++k) Y[b * ldy + r0 + k] = bias ? r[k] + bias[r0 + k] : r[k];
      }
    } else {
      for (int64_t r = r0; r < rows; ++r) {
        const float *w = W + r * n;
        for (int64_t b = 0; b < B; ++b) {
          const float *x = X + b * n;
          float a = 0.f;
#pragma omp simd reduction(+ : a)
          for (int64_t i = 0; i < n; ++i) a += w[i] * x[i];
          Y[b * ldy + r] = bias ? a + bias[r] : a;
        }
      }
    }
  }
}

// y = x * rsqrt(mean(x^2) + eps) * w (x may alias y).
void rms(const float *x, const float *w, int64_t n, float eps, float *y) {
  float ss = 0.f;
#pragma omp simd reduction(+ : ss)
  for (int64_t i = 0; i < n; ++i) ss += x[i] * x[i];
  const float r = 1.0f / std::sqrt(ss / float(n) + eps);
#pragma omp simd
  for (int64_t i = 0; i < n; ++i) y[i] = x[i] * r * w[i];
}

// x = x * cos + rotate_half(x) * sin, rotate_half(x) = (-x[D/2:], x[:D/2]).
void rope(float *x, const float *cos, const float *sin, int64_t D) {
  const int64_t h = D / 2;
  for (int64_t i = 0; i < h; ++i) {
    const float a = x[i], b = x[i + h];
    x[i] = a * cos[i] - b * sin[i];
    x[i + h] = b * cos[i + h] + a * sin[i + h];
  }
}

inline float act(float x, int kind) {
  if (kind == 1) {  // 0.5 x (1 + tanh(y)), tanh(y) = 1 - 2 / (1 + e^2y)
    const float y = 0.7978845608028654f * (x + 0.044715f * x * x * x);  // sqrt(2 / pi) (x + 0.044715 x^3)
    return 0.5f * x * (2.0f - 2.0f / (1.0f + exp_f(2.0f * y)));
  }
  return x / (1.0f + exp_f(-x));
}

constexpr int64_t kTile = 64;  // keys per tile: a tile of K or V (64 x D floats) stays in L1 across the G heads

// Ask for rows [t0, t1) of a (L, D) block ahead of their use: one core's hardware prefetcher alone keeps too few
// cache lines in flight to read a single stream at the memory's bandwidth.
inline void prefetch_rows(const float *X, int64_t t0, int64_t t1, int64_t D) {
  const char *p = reinterpret_cast<const char *>(X + t0 * D), *e = reinterpret_cast<const char *>(X + t1 * D);
  for (; p < e; p += 64) __builtin_prefetch(p, 0, 3);
}

#if defined(__AVX2__) && defined(__FMA__)
// Eight accumulators -> one vector of their eight horizontal sums.
inline __m256 sum8(const __m256 *a) {
  const __m256 t0 = _mm256_hadd_ps(_mm256_hadd_ps(a[0], a[1]), _mm256_hadd_ps(a[2], a[3]));
  const __m256 t1 = _mm256_hadd_ps(_mm256_hadd_ps(a[4], a[5]), _mm256_hadd_ps(a[6], a[7]));
  return _mm256_add_ps(_mm256_permute2f128_ps(t0, t1, 0x20), _mm256_permute2f128_ps(t0, t1, 0x31));
}
#endif

// s[g, t] = scaling * q_g . K[t] for the G heads of one group: q (G, D), K (L, D), s (G, L).
void scores(const float *q, const float *K, int64_t L, int64_t D, int64_t G, float scaling, float *s) {
  int64_t t0 = 0;
#if defined(__AVX2__) && defined(__FMA__)
  if (D % 16 == 0) {
    const __m256 sc = _mm256_set1_ps(scaling);
    for (; t0 + 8 <= L; t0 += 8) {
      prefetch_rows(K, std::min(L, t0 + 32), std::min(L, t0 + 40), D);
      for (int64_t g = 0; g < G; ++g) {
        const float *qq = q + g * D;
        __m256 acc[8];
        for (int u = 0; u < 8; ++u) {
          const float *kt = K + (t0 + u) * D;
          __m256 x = _mm256_setzero_ps(), y = _mm256_setzero_ps();
          for (int64_t i = 0; i < D; i += 16) {
            x = _mm256_fmadd_ps(_mm256_loadu_ps(qq + i), _mm256_loadu_ps(kt + i), x);
            y = _mm256_fmadd_ps(_mm256_loadu_ps(qq + i + 8), _mm256_loadu_ps(kt + i + 8), y);
          }
          acc[u] = _mm256_add_ps(x, y);
        }
        _mm256_storeu_ps(s + g * L + t0, _mm256_mul_ps(sum8(acc), sc));
      }
    }
  }
#endif
  for (int64_t t = t0; t < L; ++t)
    for (int64_t g = 0; g < G; ++g) {
      const float *qq = q + g * D, *kt = K + t * D;
      float acc = 0.f;
#pragma omp simd reduction(+ : acc)
      for (int64_t i = 0; i < D; ++i) acc += qq[i] * kt[i];
      s[g * L + t] = acc * scaling;
    }
}

// o_g = sum_t p[g, t] V[t] for the G heads: p (G, L), V (L, D), o (G, D) (overwritten).
void weighted_sum(const float *p, const float *V, int64_t L, int64_t D, int64_t G, float *o) {
  std::fill(o, o + G * D, 0.f);
#if defined(__AVX2__) && defined(__FMA__)
  if (D % 32 == 0) {
    for (int64_t t0 = 0; t0 < L; t0 += kTile) {
      const int64_t t1 = std::min(L, t0 + kTile);
      prefetch_rows(V, t1, std::min(L, t1 + kTile), D);
      for (int64_t g = 0; g < G; ++g)
        for (int64_t i = 0; i < D; i += 32) {  // four accumulators in registers across the tile
          float *og = o + g * D + i;
          __m256 a0 = _mm256_loadu_ps(og), a1 = _mm256_loadu_ps(og + 8), a2 = _mm256_loadu_ps(og + 16),
                 a3 = _mm256_loadu_ps(og + 24);
          for (int64_t t = t0; t < t1; ++t) {
            const __m256 w = _mm256_set1_ps(p[g * L + t]);
            const float *vt = V + t * D + i;
            a0 = _mm256_fmadd_ps(w, _mm256_loadu_ps(vt), a0);
            a1 = _mm256_fmadd_ps(w, _mm256_loadu_ps(vt + 8), a1);
            a2 = _mm256_fmadd_ps(w, _mm256_loadu_ps(vt + 16), a2);
            a3 = _mm256_fmadd_ps(w, _mm256_loadu_ps(vt + 24), a3);
          }
          _mm256_storeu_ps(og, a0), _mm256_storeu_ps(og + 8, a1), _mm256_storeu_ps(og + 16, a2);
          _mm256_storeu_ps(og + 24, a3);
        }
    }
    return;
  }
#endif
  for (int64_t t = 0; t < L; ++t)
    for (int64_t g = 0; g < G; ++g) {
      const float w = p[g * L + t], *vt = V + t * D;
      float *og = o + g * D;
#pragma omp simd
      for (int64_t i = 0; i < D; ++i) og[i] += w * vt[i];
    }
}

// One (row b, KV head j) group: its query heads' norm + rope, its key's norm + rope, the new column written into
// the cache, then attention of the G query heads over columns 0..n.
void attend(const DecodeModel &m, const DecodeLayer &ly, const DecodeCall &c, size_t li, int64_t b, int64_t j,
            float *q, float *k, const float *v, float *a, std::vector<float> &s) {
  const int64_t D = m.D, G = m.H / m.Hkv, L = c.n + 1, cap = c.cap[li];
  const float *cs = ly.sliding ? c.cos_sliding : c.cos_full, *sn = ly.sliding ? c.sin_sliding : c.sin_full;
  const uint8_t *mask = ly.sliding ? c.mask_sliding : c.mask_full;  // (B, L) or null
  cs += b * D;
  sn += b * D;
  float *kb = k + (b * m.Hkv + j) * D;
  if (ly.k_norm) rms(kb, ly.k_norm, D, m.eps, kb);
  rope(kb, cs, sn, D);
  float *K = c.k[li] + (b * m.Hkv + j) * cap * D, *V = c.v[li] + (b * m.Hkv + j) * cap * D;
  std::copy(kb, kb + D, K + c.n * D);
  std::copy(v + (b * m.Hkv + j) * D, v + (b * m.Hkv + j + 1) * D, V + c.n * D);
  float *qg = q + (b * m.H + j * G) * D;
  for (int64_t g = 0; g < G; ++g) {
    if (ly.q_norm) rms(qg + g * D, ly.q_norm, D, m.eps, qg + g * D);
    rope(qg + g * D, cs, sn, D);
  }
  s.resize(size_t(G * L));
  scores(qg, K, L, D, G, ly.scaling, s.data());
  const uint8_t *mb = mask ? mask + b * L : nullptr;
  for (int64_t g = 0; g < G; ++g) {
    float *sg = s.data() + g * L, mx = -std::numeric_limits<float>::infinity(), sum = 0.f;
    for (int64_t t = 0; t < L; ++t)
      if (!mb || mb[t]) mx = std::max(mx, sg[t]);
#pragma omp simd reduction(+ : sum)
    for (int64_t t = 0; t < L; ++t) {
      const float e = exp_f(sg[t] - mx);
      sg[t] = (!mb || mb[t]) ? e : 0.f;
      sum += sg[t];
    }
    const float inv = sum > 0.f ? 1.0f / sum : 0.f;  // a row with every key masked gets zeros
#pragma omp simd
    for (int64_t t = 0; t < L; ++t) sg[t] *= inv;
  }
  weighted_sum(s.data(), V, L, D, G, a + (b * m.H + j * G) * D);
}

// h += rms(o, norm) (or h += o without a norm), row by row; o may be overwritten.
void add_residual(float *h, float *o, const float *norm, int64_t B, int64_t d, float eps) {
  for (int64_t b = 0; b < B; ++b) {
    float *ob = o + b * d, *hb = h + b * d;
    if (norm) rms(ob, norm, d, eps, ob);
    for (int64_t i = 0; i < d; ++i) hb[i] += ob[i];
  }
}

}  // namespace

void decode_step_cpu(const DecodeModel &m, const DecodeCall &c, int num_threads) {
  const int64_t B = c.B, d = m.d, HD = m.H * m.D, KD = m.Hkv * m.D, I = m.I;
  std::vector<float> h(c.x, c.x + B * d), t(size_t(B * d)), q(size_t(B * HD)), k(size_t(B * KD)),
      v(size_t(B * KD)), a(size_t(B * HD)), o(size_t(B * d)), g(size_t(B * I)), u(size_t(B * I));
  const int nt = num_threads > 0 ? num_threads : omp_get_max_threads();
#pragma omp parallel num_threads(nt)
  {
    std::vector<float> scores;
    for (size_t li = 0; li < m.layers.size(); ++li) {
      const DecodeLayer &ly = m.layers[li];
#pragma omp single
      for (int64_t b = 0; b < B; ++b) rms(h.data() + b * d, ly.attn_in, d, m.eps, t.data() + b * d);
      gemv(ly.wq, ly.bq, t.data(), B, d, HD, q.data(), HD);
      gemv(ly.wk, ly.bk, t.data(), B, d, KD, k.data(), KD);
      gemv(ly.wv, ly.bv, t.data(), B, d, KD, v.data(), KD);
#pragma omp barrier
#pragma omp for collapse(2) schedule(static)
      for (int64_t b = 0; b < B; ++b)
        for (int64_t j = 0; j < m.Hkv; ++j) attend(m, ly, c, li, b, j, q.data(), k.data(), v.data(), a.data(), scores);
      gemv(ly.wo, ly.bo, a.data(), B, HD, d, o.data(), d);
#pragma omp barrier
#pragma omp single
      {
        add_residual(h.data(), o.data(), ly.attn_out, B, d, m.eps);
        for (int64_t b = 0; b < B; ++b) rms(h.data() + b * d, ly.mlp_in, d, m.eps, t.data() + b * d);
      }
      gemv(ly.wg, nullptr, t.data(), B, d, I, g.data(), I);
      gemv(ly.wu, nullptr, t.data(), B, d, I, u.data(), I);
#pragma omp barrier
#pragma omp for schedule(static)
      for (int64_t i = 0; i < B * I; ++i) g[i] = act(g[i], m.act) * u[i];
      gemv(ly.wd, nullptr, g.data(), B, I, d, o.data(), d);
#pragma omp barrier
#pragma omp single
      add_residual(h.data(), o.data(), ly.mlp_out, B, d, m.eps);
    }
#pragma omp single
    for (int64_t b = 0; b < B; ++b) {
      rms(h.data() + b * d, m.final_norm, d, m.eps, t.data() + b * d);
      if (c.hidden) std::copy(t.data() + b * d, t.data() + (b + 1) * d, c.hidden + b * d);
    }
    gemv(m.lm_head, nullptr, t.data(), B, d, m.vocab, c.logits, m.vocab);
  }
}
