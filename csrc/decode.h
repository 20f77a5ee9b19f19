// The hand-fused decode step (CPU, fp32): one new token per row through every decoder layer of a
// Qwen2 / Qwen3 / Gemma 3 style LLM, its K/V written into the caller's cache buffers, and the logits.
//
// Per layer (pre-norm; the optional norms are Gemma 3's sandwich norms, qk norms are Qwen3's / Gemma 3's):
//   t = rms(h, attn_in)                                   (B, d)
//   q = t Wq^T + bq, k = t Wk^T + bk, v = t Wv^T + bv     (B, H*D), (B, Hkv*D), (B, Hkv*D)
//   q, k = rms_per_head(q, q_norm), rms_per_head(k, k_norm)    if qk norms
//   q, k = rope(q, cos, sin), rope(k, cos, sin)           rotate_half form; cos/sin (B, D) of the layer's type
//   K[b, j, n], V[b, j, n] = k, v                         the cache's column n (the new token)
//   a = softmax(scaling * q K^T + mask) V                 over columns 0..n; GQA: head i reads KV head i / (H/Hkv)
//   o = a Wo^T + bo; o = rms(o, attn_out) if given; h += o
//   t = rms(h, mlp_in); m = act(t Wg^T) * (t Wu^T)        (B, I); act: silu or gelu (tanh form)
//   y = m Wd^T; y = rms(y, mlp_out) if given; h += y
// then logits = rms(h, final_norm) W_lm^T               (B, vocab)
// rms(x, w) = x * rsqrt(mean(x^2) + eps) * w; w is the multiplier as stored by the caller (Gemma's 1 + weight).
//
// Every float is fp32 and C-contiguous; accumulation in fp32 (the same rounding class as eager PyTorch, not
// bit-identical). This header is the math's interface; csrc/decode_api.cpp is the only place arguments are checked.
#pragma once
#include <cstdint>
#include <vector>

struct DecodeLayer {
  const float *attn_in = nullptr;                       // (d,)
  const float *wq = nullptr, *bq = nullptr;             // (H*D, d), (H*D,) or null
  const float *wk = nullptr, *bk = nullptr;             // (Hkv*D, d), (Hkv*D,) or null
  const float *wv = nullptr, *bv = nullptr;             // (Hkv*D, d), (Hkv*D,) or null
  const float *q_norm = nullptr, *k_norm = nullptr;     // (D,), (D,) or both null
  const float *wo = nullptr, *bo = nullptr;             // (d, H*D), (d,) or null
  const float *attn_out = nullptr;                      // (d,) or null
  const float *mlp_in = nullptr;                        // (d,)
  const float *wg = nullptr, *wu = nullptr;             // (I, d), (I, d)
  const float *wd = nullptr;                            // (d, I)
  const float *mlp_out = nullptr;                       // (d,) or null
  bool sliding = false;                                 // takes the sliding layers' cos/sin and mask
  float scaling = 1.0f;                                 // the attention's query scale
};

struct DecodeModel {
  int64_t d = 0, H = 0, Hkv = 0, D = 0, I = 0, vocab = 0;
  float eps = 1e-6f;
  int act = 0;  // 0: silu, 1: gelu (tanh approximation)
  std::vector<DecodeLayer> layers;
  const float *final_norm = nullptr;  // (d,)
  const float *lm_head = nullptr;     // (vocab, d)
};

// One step's tensors. K/V cache of layer l: (B, Hkv, cap[l], D); column n is written, columns 0..n are read.
// Masks (B, n + 1) of uint8, nonzero = the key is attended; null = every column. Rope (B, D).
struct DecodeCall {
  int64_t B = 0, n = 0;
  const float *x = nullptr;  // (B, d): the new tokens' embeddings
  const float *cos_full = nullptr, *sin_full = nullptr, *cos_sliding = nullptr, *sin_sliding = nullptr;
  const uint8_t *mask_full = nullptr, *mask_sliding = nullptr;
  std::vector<float *> k, v;
  std::vector<int64_t> cap;
  float *logits = nullptr;  // (B, vocab)
  float *hidden = nullptr;  // (B, d) the final norm's output, or null
};

void decode_step_cpu(const DecodeModel &m, const DecodeCall &c, int num_threads);
