// Branch-free float math the CPU kernels share, so loops over it vectorise (csrc/reasoner_cpu.cpp,
// csrc/decode_cpu.cpp).
#pragma once
#include <cstdint>

inline float bits_f(uint32_t u) { return __builtin_bit_cast(float, u); }
inline uint32_t f_bits(float f) { return __builtin_bit_cast(uint32_t, f); }

// exp for x in float range: 2^n * p(r), |r| <= ln2/2, Cephes' degree-6 polynomial (relative error ~1e-7).
inline float exp_f(float x) {
  x = x < -87.0f ? -87.0f : x;
  x = x > 88.0f ? 88.0f : x;
  const float t = x * 1.44269504088896341f + 12582912.0f;  // 1.5 * 2^23: round to nearest integer
  const float n = t - 12582912.0f;
  const int32_t i = int32_t(f_bits(t)) - 0x4B400000;
  const float r = x - n * 0.693359375f + n * 2.12194440e-4f;
  float p = 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  return p * bits_f(uint32_t(i + 127) << 23);
}
