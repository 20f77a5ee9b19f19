// CUDA implementation: own tiled GEMMs (bf16 on tensor cores via mma.sync m16n8k16, fp32 on CUDA cores),
// fused epilogues (bias, GELU, sigmoid, gate multiply), then a gather kernel for the scatter-add. No cuBLAS.
// Follows the contract in reasoner.h: fp32 accumulation and epilogues, h1/h2/g/r stored in the I/O dtype,
// u kept fp32 until the single rounding of out.
#include <cuda_bf16.h>
#include <cuda_runtime.h>

#include <cstdint>
#include <memory>
#include <stdexcept>
#include <string>
#include <type_traits>

#include "reasoner.h"

#define CUDA_CHECK(x)                                                                                   \
  do {                                                                                                  \
    cudaError_t err_ = (x);                                                                             \
    if (err_ != cudaSuccess)                                                                            \
      throw std::runtime_error(std::string("edgevr._C_cuda: ") + #x + ": " + cudaGetErrorString(err_)); \
  } while (0)

namespace {

using bf16 = __nv_bfloat16;
enum Epi { BIAS, GELU, SIGMOID, GATE };  // GATE: v * gate[row, col] (gate in the I/O dtype W)

__device__ __forceinline__ float to_f(float x) { return x; }
__device__ __forceinline__ float to_f(bf16 x) { return __bfloat162float(x); }
template <class T> __device__ __forceinline__ T from_f(float x);
template <> __device__ __forceinline__ float from_f<float>(float x) { return x; }
template <> __device__ __forceinline__ bf16 from_f<bf16>(float x) { return __float2bfloat16_rn(x); }

template <Epi E, class W, class Out>
__device__ __forceinline__ void epilogue(Out *C, const W *bias, const W *gate, int64_t M, int64_t N, int64_t r,
                                         int64_t c, float v) {
  if (r >= M || c >= N) return;
  v += to_f(bias[c]);
  if (E == GELU) v = 0.5f * v * (1.f + erff(v * 0.70710678118654752f));
  if (E == SIGMOID) v = 1.f / (1.f + expf(-v));
  if (E == GATE) v *= to_f(gate[r * N + c]);
  C[r * N + c] = from_f<Out>(v);
}

// ---- bf16: C (M, N) = epi(A (M, K) . B (N, K)^T + bias) with tensor-core MMA ------------------------------
constexpr int TBM = 64, TBN = 64, TBK = 32, TPAD = 8;  // 4 warps, 2 x 2, each 32 x 32

__device__ __forceinline__ void mma_bf16(float (&d)[4], const uint32_t (&a)[4], const uint32_t (&b)[2]) {
  asm volatile(
      "mma.sync.aligned.m16n8k16.row.col.f32.bf16.bf16.f32 {%0,%1,%2,%3}, {%4,%5,%6,%7}, {%8,%9}, "
      "{%0,%1,%2,%3};\n"
      : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3])
      : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "r"(b[0]), "r"(b[1]));
}

// 8 consecutive bf16 of row `r`, cols [k, k+8) into shared memory, zero outside (rows, K).
__device__ __forceinline__ void load8(bf16 *dst, const bf16 *src, int64_t r, int64_t rows, int64_t k, int64_t K,
                                      bool vec) {
  if (vec && r < rows && k + 8 <= K) {
    *reinterpret_cast<uint4 *>(dst) = *reinterpret_cast<const uint4 *>(src + r * K + k);
  } else {
    for (int i = 0; i < 8; ++i) dst[i] = (r < rows && k + i < K) ? src[r * K + k + i] : __float2bfloat16_rn(0.f);
  }
}

template <Epi E, class Out>
__global__ void __launch_bounds__(128) gemm_bf16(const bf16 *A, const bf16 *B, const bf16 *bias, const bf16 *gate,
                                                 Out *C, int64_t M, int64_t N, int64_t K, bool vec) {
  __shared__ __align__(16) bf16 As[TBM][TBK + TPAD];
  __shared__ __align__(16) bf16 Bs[TBN][TBK + TPAD];
  const int tid = threadIdx.x, warp = tid / 32, lane = tid % 32, g = lane / 4, t = lane % 4;
  const int wm = warp / 2 * 32, wn = warp % 2 * 32;
  const int64_t m0 = int64_t(blockIdx.y) * TBM, n0 = int64_t(blockIdx.x) * TBN;
  float acc[2][4][4] = {};
  for (int64_t k0 = 0; k0 < K; k0 += TBK) {
    for (int c = tid; c < TBM * TBK / 8; c += blockDim.x) {
      const int r = c / (TBK / 8), kk = c % (TBK / 8) * 8;
      load8(&As[r][kk], A, m0 + r, M, k0 + kk, K, vec);
      load8(&Bs[r][kk], B, n0 + r, N, k0 + kk, K, vec);
    }
    __syncthreads();
#pragma unroll
    for (int ks = 0; ks < TBK; ks += 16) {
      uint32_t a[2][4], b[4][2];
#pragma unroll
      for (int mi = 0; mi < 2; ++mi) {  // A fragment: rows g, g+8; cols 2t, 2t+1 (+8)
        const int r = wm + mi * 16 + g;
        a[mi][0] = *reinterpret_cast<const uint32_t *>(&As[r][ks + 2 * t]);
        a[mi][1] = *reinterpret_cast<const uint32_t *>(&As[r + 8][ks + 2 * t]);
        a[mi][2] = *reinterpret_cast<const uint32_t *>(&As[r][ks + 2 * t + 8]);
        a[mi][3] = *reinterpret_cast<const uint32_t *>(&As[r + 8][ks + 2 * t + 8]);
      }
#pragma unroll
      for (int ni = 0; ni < 4; ++ni) {  // B fragment: col g; k 2t, 2t+1 (+8)
        const int c = wn + ni * 8 + g;
        b[ni][0] = *reinterpret_cast<const uint32_t *>(&Bs[c][ks + 2 * t]);
        b[ni][1] = *reinterpret_cast<const uint32_t *>(&Bs[c][ks + 2 * t + 8]);
      }
#pragma unroll
      for (int mi = 0; mi < 2; ++mi)
#pragma unroll
        for (int ni = 0; ni < 4; ++ni) mma_bf16(acc[mi][ni], a[mi], b[ni]);
    }
    __syncthreads();
  }
#pragma unroll
  for (int mi = 0; mi < 2; ++mi)
#pragma unroll
    for (int ni = 0; ni < 4; ++ni)
#pragma unroll
      for (int e = 0; e < 4; ++e)  // C fragment: rows g (e < 2), g+8; cols 2t + e%2
        epilogue<E>(C, bias, gate, M, N, m0 + wm + mi * 16 + g + (e / 2) * 8, n0 + wn + ni * 8 + 2 * t + e % 2,
                    acc[mi][ni][e]);
}

// ---- fp32: same contract on CUDA cores, 64 x 64 tile, 4 x 4 outputs per thread ------------------------------
constexpr int FBM = 64, FBN = 64, FBK = 16;

template <Epi E, class Out>
__global__ void __launch_bounds__(256) gemm_f32(const float *A, const float *B, const float *bias, const float *gate,
                                                Out *C, int64_t M, int64_t N, int64_t K) {
  __shared__ float As[FBK][FBM + 4], Bs[FBK][FBN + 4];  // k-major
  const int tid = threadIdx.x, tx = tid % 16, ty = tid / 16;
  const int64_t m0 = int64_t(blockIdx.y) * FBM, n0 = int64_t(blockIdx.x) * FBN;
  float acc[4][4] = {};
  for (int64_t k0 = 0; k0 < K; k0 += FBK) {
    for (int e = tid; e < FBM * FBK; e += blockDim.x) {
      const int r = e / FBK, kk = e % FBK;
      As[kk][r] = (m0 + r < M && k0 + kk < K) ? A[(m0 + r) * K + k0 + kk] : 0.f;
      Bs[kk][r] = (n0 + r < N && k0 + kk < K) ? B[(n0 + r) * K + k0 + kk] : 0.f;
    }
    __syncthreads();
#pragma unroll
    for (int kk = 0; kk < FBK; ++kk) {
      float a[4], b[4];
#pragma unroll
      for (int i = 0; i < 4; ++i) a[i] = As[kk][ty + 16 * i], b[i] = Bs[kk][tx + 16 * i];
#pragma unroll
      for (int i = 0; i < 4; ++i)
#pragma unroll
        for (int j = 0; j < 4; ++j) acc[i][j] = fmaf(a[i], b[j], acc[i][j]);
    }
    __syncthreads();
  }
#pragma unroll
  for (int i = 0; i < 4; ++i)
#pragma unroll
    for (int j = 0; j < 4; ++j) epilogue<E>(C, bias, gate, M, N, m0 + ty + 16 * i, n0 + tx + 16 * j, acc[i][j]);
}

template <Epi E, class W, class Out>
void gemm(const W *A, const W *B, const W *bias, const W *gate, Out *C, int64_t M, int64_t N, int64_t K,
          cudaStream_t st) {
  if constexpr (std::is_same_v<W, bf16>) {
    const bool vec = K % 8 == 0 && reinterpret_cast<uintptr_t>(A) % 16 == 0 && reinterpret_cast<uintptr_t>(B) % 16 == 0;
    const dim3 grid(unsigned((N + TBN - 1) / TBN), unsigned((M + TBM - 1) / TBM));
    gemm_bf16<E, Out><<<grid, 128, 0, st>>>(A, B, bias, gate, C, M, N, K, vec);
  } else {
    const dim3 grid(unsigned((N + FBN - 1) / FBN), unsigned((M + FBM - 1) / FBM));
    gemm_f32<E, Out><<<grid, 256, 0, st>>>(A, B, bias, gate, C, M, N, K);
  }
  CUDA_CHECK(cudaGetLastError());
}

// out[p] = pe[p] + u[tok[p] * n + slot[p]], one block per patch; a bad index gives a NaN row.
template <class T, class I>
__global__ void scatter_add(const T *pe, const float *u, const I *tok, const I *slot, T *out, int64_t V,
                            int64_t ntok, int64_t n) {
  const int64_t p = blockIdx.x, tk = tok[p], s = slot[p];
  const bool ok = tk >= 0 && tk < ntok && s >= 0 && s < n;
  for (int64_t v = threadIdx.x; v < V; v += blockDim.x)
    out[p * V + v] = from_f<T>(ok ? to_f(pe[p * V + v]) + u[(tk * n + s) * V + v] : __int_as_float(0x7fc00000));
}

struct AsyncFree {
  cudaStream_t st;
  void operator()(void *ptr) const { cudaFreeAsync(ptr, st); }
};
struct SyncFree {
  void operator()(void *ptr) const { cudaFree(ptr); }
};

void require_device() {
  if (cuda_device_count() == 0)
    throw std::runtime_error("edgevr._C_cuda: no CUDA device is available (no GPU or no usable driver)");
}

size_t align256(size_t x) { return (x + 255) / 256 * 256; }

template <class T>
void forward(const ReasonerWeights &p, const ReasonerInputs &in, cudaStream_t st) {
  const int64_t T_ = in.T, d = p.d, H = p.no_mlp ? 0 : p.H, nV = p.nV, n = p.nV / in.V;
  const auto w = [](const void *ptr) { return static_cast<const T *>(ptr); };
  const size_t sz_h = align256(T_ * H * sizeof(T)), sz_d = align256(T_ * d * sizeof(T));
  const size_t sz_u = align256(T_ * nV * sizeof(float));
  void *raw = nullptr;  // workspace: h1, h2 (T, H), g, r (T, d) in T; u (T, nV) fp32
  CUDA_CHECK(cudaMallocAsync(&raw, 2 * sz_h + 2 * sz_d + sz_u, st));
  std::unique_ptr<void, AsyncFree> ws(raw, AsyncFree{st});
  char *base = static_cast<char *>(raw);
  T *h1 = reinterpret_cast<T *>(base), *h2 = reinterpret_cast<T *>(base + sz_h);
  T *g = reinterpret_cast<T *>(base + 2 * sz_h), *r = reinterpret_cast<T *>(base + 2 * sz_h + sz_d);
  float *u = reinterpret_cast<float *>(base + 2 * sz_h + 2 * sz_d);

  const T *rin = w(in.z), *nogate = nullptr;
  if (!p.no_mlp) {
    gemm<GELU>(w(in.z), w(p.w1), w(p.b1), nogate, h1, T_, H, d, st);
    gemm<BIAS>(h1, w(p.w2), w(p.b2), nogate, h2, T_, H, H, st);
    gemm<SIGMOID>(w(in.z), w(p.wg), w(p.bg), nogate, g, T_, d, d, st);
    gemm<GATE>(h2, w(p.wp), w(p.bp), g, r, T_, d, H, st);
    rin = r;
  }
  gemm<BIAS>(rin, w(p.wu), w(p.bu), nogate, u, T_, nV, d, st);
  if (in.idx64)
    scatter_add<<<unsigned(in.P), 256, 0, st>>>(w(in.patch_embeds), u, static_cast<const int64_t *>(in.patch_token),
                                                 static_cast<const int64_t *>(in.patch_slot), static_cast<T *>(in.out),
                                                 in.V, T_, n);
  else
    scatter_add<<<unsigned(in.P), 256, 0, st>>>(w(in.patch_embeds), u, static_cast<const int32_t *>(in.patch_token),
                                                 static_cast<const int32_t *>(in.patch_slot), static_cast<T *>(in.out),
                                                 in.V, T_, n);
  CUDA_CHECK(cudaGetLastError());
}

}  // namespace

int cuda_device_count() {
  int n = 0;
  if (cudaGetDeviceCount(&n) != cudaSuccess) {
    cudaGetLastError();  // clear the sticky "no driver / no device" error
    return 0;
  }
  return n;
}

void reasoner_forward_cuda(const ReasonerWeights &w, const ReasonerInputs &in, void *stream) {
  require_device();
  if (in.P == 0) return;
  cudaPointerAttributes attr{};  // run on the device that holds the data (this module has its own cudart)
  CUDA_CHECK(cudaPointerGetAttributes(&attr, in.z));
  if (attr.type == cudaMemoryTypeDevice) CUDA_CHECK(cudaSetDevice(attr.device));
  const auto st = static_cast<cudaStream_t>(stream);
  if (w.dtype == DType::bf16) forward<bf16>(w, in, st);
  else forward<float>(w, in, st);
}

void reasoner_forward_cuda_host_inputs(const ReasonerWeights &w, const ReasonerInputs &h) {
  require_device();
  if (h.P == 0) return;
  const size_t e = w.dtype == DType::bf16 ? 2 : 4, ix = h.idx64 ? 8 : 4;
  const size_t bz = h.T * w.d * e, bi = h.P * ix, bpe = h.P * h.V * e;
  void *raw = nullptr;  // z, patch_token, patch_slot, patch_embeds, out
  CUDA_CHECK(cudaMalloc(&raw, align256(bz) + 2 * align256(bi) + 2 * align256(bpe)));
  std::unique_ptr<void, SyncFree> buf(raw);
  char *at = static_cast<char *>(raw);
  ReasonerInputs d = h;
  const auto up = [&](const void *src, size_t bytes) {
    CUDA_CHECK(cudaMemcpy(at, src, bytes, cudaMemcpyHostToDevice));
    void *dst = at;
    at += align256(bytes);
    return dst;
  };
  d.z = up(h.z, bz);
  d.patch_token = up(h.patch_token, bi);
  d.patch_slot = up(h.patch_slot, bi);
  d.patch_embeds = up(h.patch_embeds, bpe);
  d.out = at;
  reasoner_forward_cuda(w, d, nullptr);
  CUDA_CHECK(cudaMemcpy(h.out, d.out, bpe, cudaMemcpyDeviceToHost));
}

void *cuda_malloc(size_t bytes) {
  require_device();
  void *ptr = nullptr;
  CUDA_CHECK(cudaMalloc(&ptr, bytes));
  return ptr;
}
void cuda_free(void *ptr) { CUDA_CHECK(cudaFree(ptr)); }
void cuda_memcpy(void *dst, const void *src, size_t bytes) { CUDA_CHECK(cudaMemcpy(dst, src, bytes, cudaMemcpyDefault)); }
void cuda_synchronize() { CUDA_CHECK(cudaDeviceSynchronize()); }
