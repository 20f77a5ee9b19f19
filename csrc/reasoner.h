// The fused visual-reasoner op (H = hidden width, 2d in edgevr): gated MLP -> patch unmerger -> scatter-add onto patch embeddings.
//   h1 = gelu(z w1^T + b1); h2 = h1 w2^T + b2; m = h2 wp^T + bp; g = sigmoid(z wg^T + bg)
//   r = no_mlp ? z : g * m;  u = (r wu^T + bu).view(T, n, V)
//   out[p] = patch_embeds[p] + u[patch_token[p], patch_slot[p]]
// Every float array has one dtype: fp32, or bf16 stored as uint16 bits. Accumulation is fp32.
#pragma once
#include <cstddef>
#include <cstdint>

struct ReasonerParams {
  const void *z;                        // (T, d)
  const void *w1, *b1;                  // (H, d), (H)   H = hidden width, 2d in edgevr's reasoner
  const void *w2, *b2;                  // (H, H), (H)
  const void *wp, *bp;                  // (d, H), (d)
  const void *wg, *bg;                  // (d, d), (d)
  const void *wu, *bu;                  // (n*V, d), (n*V)
  const void *patch_token, *patch_slot; // (P), int32 or int64
  const void *patch_embeds;             // (P, V)
  void *out;                            // (P, V); may alias patch_embeds
  int64_t T, d, H, n, V, P;
  bool bf16, idx64, no_mlp;
  int num_threads;                      // CPU only; <= 0 means omp_get_max_threads()
};

// All pointers are host pointers; indices must already be range-checked.
void reasoner_forward_cpu(const ReasonerParams &p);

// All pointers are device pointers; `stream` is a cudaStream_t. Out-of-range indices give NaN rows.
void reasoner_forward_cuda(const ReasonerParams &p, void *stream);
// Host pointers, checked: copies to the current device, runs, copies `out` back. Synchronous.
void reasoner_forward_cuda_host(const ReasonerParams &p);
// 0 when there is no usable driver or GPU.
int cuda_device_count();
// The CUDA entries throw std::runtime_error (RuntimeError in Python) on any CUDA error.
// Buffer helpers for callers without a CUDA framework (benchmarks, tests). cuda_memcpy: any direction.
void *cuda_malloc(size_t bytes);
void cuda_free(void *ptr);
void cuda_memcpy(void *dst, const void *src, size_t bytes);
void cuda_synchronize();
