// The host API of the hand-fused decode step (module edgevr._C, CPU only): every argument is checked here, then
// csrc/decode_cpu.cpp runs. The math and the shapes are in csrc/decode.h.
//
// Addresses only (torch tensors, read in place, no copies): DecodePack.from_ptrs borrows one LLM's weights; its
// step_ptr runs one token per row. The caller (edgevr.nativestep) checks each tensor's shape, dtype and
// contiguity against the sizes given here and keeps the memory alive and unchanged while the pack is used.
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <map>
#include <string>
#include <vector>

#include "decode.h"

namespace py = pybind11;
using namespace py::literals;

namespace {

[[noreturn]] void value_error(const std::string &m) { throw py::value_error(std::string("decode: ") + m); }

const float *addr(const std::map<std::string, uintptr_t> &ptrs, const std::string &key, bool required, size_t l) {
  const auto it = ptrs.find(key);
  const uintptr_t p = it == ptrs.end() ? 0 : it->second;
  if (required && p == 0) value_error("layer " + std::to_string(l) + ": " + key + " is required (address 0 given)");
  return reinterpret_cast<const float *>(p);
}

struct DecodePack {
  DecodeModel m;

  static DecodePack from_ptrs(int64_t d, int64_t H, int64_t Hkv, int64_t D, int64_t I, int64_t vocab, float eps,
                              const std::string &act, const std::vector<std::map<std::string, uintptr_t>> &layers,
                              const std::vector<bool> &sliding, const std::vector<float> &scaling,
                              uintptr_t final_norm, uintptr_t lm_head) {
    // d: hidden width; H / Hkv: query / key-value heads; D: head_dim; I: MLP width; vocab: lm_head rows.
    if (d < 1 || H < 1 || Hkv < 1 || D < 2 || I < 1 || vocab < 1)
      value_error("d, H, Hkv, I and vocab must be >= 1 and D >= 2");
    if (H % Hkv) value_error("H = " + std::to_string(H) + " must be a multiple of Hkv = " + std::to_string(Hkv));
    if (D % 2) value_error("D = " + std::to_string(D) + " must be even (rotate_half rope)");
    if (!(eps > 0.f)) value_error("eps must be > 0");
    if (act != "silu" && act != "gelu_tanh") value_error("act must be silu or gelu_tanh, got " + act);
    if (layers.empty()) value_error("at least one layer is required");
    if (sliding.size() != layers.size() || scaling.size() != layers.size())
      value_error("sliding and scaling need one entry per layer (" + std::to_string(layers.size()) + ")");
    if (!final_norm || !lm_head) value_error("final_norm and lm_head are required (address 0 given)");
    static const char *known[] = {"attn_in", "wq", "bq", "wk", "bk", "wv", "bv", "q_norm", "k_norm", "wo", "bo",
                                  "attn_out", "mlp_in", "wg", "wu", "wd", "mlp_out"};
    DecodePack p;
    p.m = DecodeModel{d, H, Hkv, D, I, vocab, eps, act == "gelu_tanh" ? 1 : 0, {}, nullptr, nullptr};
    p.m.final_norm = reinterpret_cast<const float *>(final_norm);
    p.m.lm_head = reinterpret_cast<const float *>(lm_head);
    for (size_t l = 0; l < layers.size(); ++l) {
      const auto &w = layers[l];
      for (const auto &kv : w) {
        bool ok = false;
        for (const char *k : known) ok = ok || kv.first == k;
        if (!ok) value_error("layer " + std::to_string(l) + ": unknown weight " + kv.first);
      }
      DecodeLayer ly;
      ly.attn_in = addr(w, "attn_in", true, l);                                   // (d,)
      ly.wq = addr(w, "wq", true, l), ly.bq = addr(w, "bq", false, l);            // (H*D, d), (H*D,)
      ly.wk = addr(w, "wk", true, l), ly.bk = addr(w, "bk", false, l);            // (Hkv*D, d), (Hkv*D,)
      ly.wv = addr(w, "wv", true, l), ly.bv = addr(w, "bv", false, l);            // (Hkv*D, d), (Hkv*D,)
      ly.q_norm = addr(w, "q_norm", false, l), ly.k_norm = addr(w, "k_norm", false, l);  // (D,), (D,)
      if (!ly.q_norm != !ly.k_norm) value_error("layer " + std::to_string(l) + ": q_norm and k_norm go together");
      ly.wo = addr(w, "wo", true, l), ly.bo = addr(w, "bo", false, l);            // (d, H*D), (d,)
      ly.attn_out = addr(w, "attn_out", false, l);                                // (d,)
      ly.mlp_in = addr(w, "mlp_in", true, l);                                     // (d,)
      ly.wg = addr(w, "wg", true, l), ly.wu = addr(w, "wu", true, l);             // (I, d), (I, d)
      ly.wd = addr(w, "wd", true, l);                                             // (d, I)
      ly.mlp_out = addr(w, "mlp_out", false, l);                                  // (d,)
      ly.sliding = sliding[l];
      if (!(scaling[l] > 0.f)) value_error("layer " + std::to_string(l) + ": scaling must be > 0");
      ly.scaling = scaling[l];
      p.m.layers.push_back(ly);
    }
    return p;
  }

  void step_ptr(uintptr_t x, uintptr_t logits, int64_t B, int64_t n, const std::vector<uintptr_t> &k,
                const std::vector<uintptr_t> &v, const std::vector<int64_t> &cap, uintptr_t cos_full,
                uintptr_t sin_full, uintptr_t cos_sliding, uintptr_t sin_sliding, uintptr_t mask_full,
                uintptr_t mask_sliding, uintptr_t hidden, int num_threads) const {
    // x (B, d); logits (B, vocab); k[l], v[l] (B, Hkv, cap[l], D); cos/sin (B, D); masks (B, n + 1) uint8.
    const size_t nl = m.layers.size();
    if (B < 1) value_error("B must be >= 1");
    if (n < 0) value_error("n must be >= 0");
    if (!x || !logits) value_error("x and logits are required (address 0 given)");
    if (k.size() != nl || v.size() != nl || cap.size() != nl)
      value_error("k, v and cap need one entry per layer (" + std::to_string(nl) + ")");
    if (!cos_full || !sin_full) value_error("cos_full and sin_full are required");
    bool any_sliding = false;
    for (size_t l = 0; l < nl; ++l) {
      if (!k[l] || !v[l]) value_error("layer " + std::to_string(l) + ": its K/V buffers are required");
      if (cap[l] <= n)
        value_error("layer " + std::to_string(l) + ": capacity " + std::to_string(cap[l]) + " has no column n = " +
                    std::to_string(n));
      any_sliding = any_sliding || m.layers[l].sliding;
    }
    if (any_sliding && (!cos_sliding || !sin_sliding)) value_error("sliding layers need cos_sliding and sin_sliding");
    DecodeCall c;
    c.B = B, c.n = n;
    c.x = reinterpret_cast<const float *>(x);
    c.logits = reinterpret_cast<float *>(logits);
    c.hidden = reinterpret_cast<float *>(hidden);
    c.cos_full = reinterpret_cast<const float *>(cos_full), c.sin_full = reinterpret_cast<const float *>(sin_full);
    c.cos_sliding = reinterpret_cast<const float *>(cos_sliding);
    c.sin_sliding = reinterpret_cast<const float *>(sin_sliding);
    c.mask_full = reinterpret_cast<const uint8_t *>(mask_full);
    c.mask_sliding = reinterpret_cast<const uint8_t *>(mask_sliding);
    for (size_t l = 0; l < nl; ++l) {
      c.k.push_back(reinterpret_cast<float *>(k[l]));
      c.v.push_back(reinterpret_cast<float *>(v[l]));
    }
    c.cap = cap;
    py::gil_scoped_release nogil;
    decode_step_cpu(m, c, num_threads);
  }
};

}  // namespace

void register_decode(py::module_ &m) {
  py::class_<DecodePack>(m, "DecodePack",
                         "One LLM's decoder weights for the hand-fused fp32 decode step (csrc/decode.h), borrowed "
                         "by address: the caller keeps them alive and unchanged while the pack is used.")
      .def_static("from_ptrs", &DecodePack::from_ptrs, py::kw_only(), "d"_a, "H"_a, "Hkv"_a, "D"_a, "I"_a,
                  "vocab"_a, "eps"_a, "act"_a, "layers"_a, "sliding"_a, "scaling"_a, "final_norm"_a, "lm_head"_a,
                  "layers: one dict per layer of weight name -> address (csrc/decode.h's DecodeLayer names).")
      .def("step_ptr", &DecodePack::step_ptr, py::kw_only(), "x"_a, "logits"_a, "B"_a, "n"_a, "k"_a, "v"_a, "cap"_a,
           "cos_full"_a, "sin_full"_a, "cos_sliding"_a = 0, "sin_sliding"_a = 0, "mask_full"_a = 0,
           "mask_sliding"_a = 0, "hidden"_a = 0, "num_threads"_a = 0,
           "One token per row: writes column n of every layer's K/V buffers and the (B, vocab) logits.")
      .def_property_readonly("n_layers", [](const DecodePack &p) { return p.m.layers.size(); })
      .def_property_readonly("d", [](const DecodePack &p) { return p.m.d; })
      .def_property_readonly("vocab", [](const DecodePack &p) { return p.m.vocab; });
}
