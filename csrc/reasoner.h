// The fused visual-reasoner op: gated MLP -> patch unmerger -> scatter-add onto the patch embeddings.
//   h1 = gelu(z w1^T + b1)            (T, H)   H = hidden width, 2d in edgevr
//   h2 = h1 w2^T + b2                 (T, H)
//   g  = sigmoid(z wg^T + bg)         (T, d)
//   r  = no_mlp ? z : g * (h2 wp^T + bp)   (T, d)
//   u  = (r wu^T + bu).view(T, n, V)  (T, n, V)   n = slots per token, nV = n * V
//   out[p] = patch_embeds[p] + u[patch_token[p], patch_slot[p]]   (P, V)
//
// Storage / accumulation contract (CPU and CUDA alike):
//   * every float array -- z, the ten weights/biases, patch_embeds and out -- has one dtype, the I/O dtype:
//     fp32, or bf16 (stored as its 16-bit pattern);
//   * every GEMM accumulates in fp32, and its epilogue (bias, GELU, sigmoid, gate multiply, the residual add
//     onto patch_embeds) runs in fp32 on the fp32 accumulator;
//   * the activations that are stored between GEMMs -- h1, h2, g and r -- are rounded to the I/O dtype
//     (round to nearest even, as eager PyTorch does in bf16; exact in fp32). The GEMM outputs that stay
//     inside an epilogue (the pre-activations, h2 wp^T + bp, and u) are not rounded;
//   * out = round(patch_embeds + u): one rounding. out may alias patch_embeds.
// int8 weights (CPU only): the five matrices are int8 with one fp32 scale per row (W[n, k] = q[n, k] * s[n]);
// everything else is fp32 and follows the fp32 contract on the dequantised weights, which are widened to fp32
// per (chunk, k block) just before the GEMM reads them.
// GELU is the erf form: erf as PyTorch's vectorised CPU kernel evaluates it (Abramowitz-Stegun 7.1.26,
// |error| <= 1.5e-7) on CPU, erff on CUDA.
//
// This header is the math's interface; csrc/reasoner_api.cpp is the only place arguments are checked.
#pragma once
#include <cstddef>
#include <cstdint>
#include <string>

enum class DType : int { f32 = 0, bf16 = 1, i8w = 2 };  // i8w: int8 matrices + fp32 row scales, fp32 I/O

// One reasoner's weights (torch nn.Linear layout), C-contiguous, all of `dtype` (i8w: matrices int8, biases
// fp32). Host pointers for the CPU kernel, device pointers for the CUDA kernel. In no_mlp mode w1..bg are unused
// (may be null) and H = 0.
struct ReasonerWeights {
  const void *w1 = nullptr, *b1 = nullptr;  // (H, d), (H,)
  const void *w2 = nullptr, *b2 = nullptr;  // (H, H), (H,)
  const void *wp = nullptr, *bp = nullptr;  // (d, H), (d,)
  const void *wg = nullptr, *bg = nullptr;  // (d, d), (d,)
  const void *wu = nullptr, *bu = nullptr;  // (nV, d), (nV,)
  // i8w only: the matrices' row scales, fp32: s1 (H,), s2 (H,), sp (d,), sg (d,), su (nV,)
  const float *s1 = nullptr, *s2 = nullptr, *sp = nullptr, *sg = nullptr, *su = nullptr;
  int64_t d = 0, H = 0, nV = 0;
  DType dtype = DType::f32;
  bool no_mlp = false;
};

// One call's tensors, C-contiguous, on the same side as the weights. Indices already range-checked on CPU
// (on CUDA an out-of-range patch gets a NaN row).
struct ReasonerInputs {
  const void *z = nullptr;             // (T, d), weights' dtype
  const void *patch_token = nullptr;   // (P,), int32 or int64
  const void *patch_slot = nullptr;    // (P,), same dtype as patch_token
  const void *patch_embeds = nullptr;  // (P, V), weights' dtype
  void *out = nullptr;                 // (P, V), weights' dtype; may alias patch_embeds
  int64_t T = 0, P = 0, V = 0;         // n = nV / V slots per token
  bool idx64 = true;
};

// ---- CPU (reasoner_cpu.cpp): GEMMs through OpenBLAS (the scipy-openblas32 wheel), loaded at run time ----
// dlopen()s the library at `path` and resolves scipy_cblas_sgemm: "" on success, else the reason.
std::string cpu_blas_load(const std::string &path);
bool cpu_blas_ready();
std::string cpu_blas_config();  // OpenBLAS's build string ("" before cpu_blas_load)
// num_threads <= 0: omp_get_max_threads(). Throws std::runtime_error before cpu_blas_load succeeded.
void reasoner_forward_cpu(const ReasonerWeights &w, const ReasonerInputs &in, int num_threads);

// ---- CUDA (reasoner_cuda.cu); every entry throws std::runtime_error on a CUDA error or without a GPU ----
int cuda_device_count();  // 0 when there is no usable driver or GPU
// Device pointers; enqueued on `stream` (a cudaStream_t, 0 = the default stream), asynchronous.
void reasoner_forward_cuda(const ReasonerWeights &w, const ReasonerInputs &in, void *stream);
// Device weights, host inputs: copies the call's inputs in, runs, copies `out` back. Synchronous.
void reasoner_forward_cuda_host_inputs(const ReasonerWeights &w, const ReasonerInputs &in);
void *cuda_malloc(size_t bytes);
void cuda_free(void *ptr);
void cuda_memcpy(void *dst, const void *src, size_t bytes);  // any direction
void cuda_synchronize();
