// Python binding of the fused reasoner op: argument checks, then the CPU (module _C) or CUDA
// (module _C_cuda, built with -DEDGEVR_WITH_CUDA) implementation. Arrays use the buffer protocol:
// fp32, or bf16 as 16-bit integer bits (uint16/int16, or an ml_dtypes bfloat16 array).
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <sstream>
#include <string>
#include <vector>

#include "reasoner.h"

namespace py = pybind11;
using namespace py::literals;

namespace {

bool is_f32(const py::array &a) { return a.dtype().kind() == 'f' && a.itemsize() == 4; }
bool is_bf16(const py::array &a) {
  const char k = a.dtype().kind();
  return a.itemsize() == 2 && (k == 'u' || k == 'i' || py::str(a.dtype()).cast<std::string>() == "bfloat16");
}
bool is_idx(const py::array &a) { return a.dtype().kind() == 'i' && (a.itemsize() == 4 || a.itemsize() == 8); }

std::string shape_str(const std::vector<int64_t> &s) {
  std::ostringstream o;
  o << "(";
  for (size_t i = 0; i < s.size(); ++i) o << (i ? ", " : "") << s[i];
  o << (s.size() == 1 ? ",)" : ")");
  return o.str();
}

py::array as_array(const py::object &o, const char *name) {
  if (o.is_none()) throw py::value_error(std::string("reasoner: ") + name + " is required (None given)");
  if (!py::isinstance<py::array>(o))
    throw py::type_error(std::string("reasoner: ") + name + " must be a numpy array, got " +
                         py::str(py::type::of(o)).cast<std::string>());
  return py::reinterpret_borrow<py::array>(o);
}

// `want` is the expected shape; `sym` spells it symbolically for the message, e.g. "(H, d)".
const void *check(const py::array &a, const char *name, const char *sym, const std::vector<int64_t> &want, bool bf16) {
  std::vector<int64_t> got(a.shape(), a.shape() + a.ndim());
  if (got != want)
    throw py::value_error(std::string("reasoner: ") + name + " must have shape " + sym + " = " + shape_str(want) +
                          ", got " + shape_str(got));
  if (bf16 ? !is_bf16(a) : !is_f32(a))
    throw py::type_error(std::string("reasoner: ") + name + " must be " +
                         (bf16 ? "bf16 bits (uint16/int16)" : "float32") + " like z, got " +
                         py::str(a.dtype()).cast<std::string>());
  if (!(a.flags() & py::array::c_style))
    throw py::value_error(std::string("reasoner: ") + name + " must be C-contiguous (use np.ascontiguousarray)");
  return a.data();
}

void check_index(const py::array &a, const char *name, int64_t P, int64_t hi, const char *hi_name) {
  if (!is_idx(a))
    throw py::type_error(std::string("reasoner: ") + name + " must be int32 or int64, got " +
                         py::str(a.dtype()).cast<std::string>());
  if (a.ndim() != 1 || a.shape(0) != P)
    throw py::value_error(std::string("reasoner: ") + name + " must have shape (P,) = " + shape_str({P}) + ", got " +
                          shape_str(std::vector<int64_t>(a.shape(), a.shape() + a.ndim())));
  if (!(a.flags() & py::array::c_style)) throw py::value_error(std::string("reasoner: ") + name + " must be C-contiguous");
  for (int64_t i = 0; i < P; ++i) {
    const int64_t v = a.itemsize() == 8 ? static_cast<const int64_t *>(a.data())[i]
                                        : static_cast<const int32_t *>(a.data())[i];
    if (v < 0 || v >= hi)
      throw py::value_error(std::string("reasoner: ") + name + "[" + std::to_string(i) + "] = " + std::to_string(v) +
                            " is out of range [0, " + hi_name + " = " + std::to_string(hi) + ")");
  }
}

ReasonerParams make_params(const py::object &z_o, const py::object &w1, const py::object &b1, const py::object &w2,
                           const py::object &b2, const py::object &wp, const py::object &bp, const py::object &wg,
                           const py::object &bg, const py::object &wu_o, const py::object &bu,
                           const py::object &patch_token_o, const py::object &patch_slot_o,
                           const py::object &patch_embeds_o, const py::object &out_o, bool no_mlp) {
  ReasonerParams p{};
  const py::array z = as_array(z_o, "z"), patch_token = as_array(patch_token_o, "patch_token");
  const py::array patch_slot = as_array(patch_slot_o, "patch_slot"), patch_embeds = as_array(patch_embeds_o, "patch_embeds");
  const py::array out = as_array(out_o, "out");
  if (!is_f32(z) && !is_bf16(z))
    throw py::type_error("reasoner: z must be float32 or bf16 bits (uint16/int16), got " +
                         py::str(z.dtype()).cast<std::string>());
  if (z.ndim() != 2) throw py::value_error("reasoner: z must have shape (T, d), got ndim " + std::to_string(z.ndim()));
  if (patch_embeds.ndim() != 2)
    throw py::value_error("reasoner: patch_embeds must have shape (P, V), got ndim " +
                          std::to_string(patch_embeds.ndim()));
  py::array wu = as_array(wu_o, "wu");
  if (wu.ndim() != 2) throw py::value_error("reasoner: wu must have shape (n*V, d), got ndim " + std::to_string(wu.ndim()));
  p.bf16 = is_bf16(z);
  p.no_mlp = no_mlp;
  p.T = z.shape(0), p.d = z.shape(1), p.P = patch_embeds.shape(0), p.V = patch_embeds.shape(1);
  if (p.d < 1 || p.V < 1) throw py::value_error("reasoner: d and V must be >= 1");
  if (wu.shape(0) % p.V != 0 || wu.shape(0) == 0)
    throw py::value_error("reasoner: wu.shape[0] = " + std::to_string(wu.shape(0)) +
                          " must be a positive multiple of V = patch_embeds.shape[1] = " + std::to_string(p.V));
  p.n = wu.shape(0) / p.V;
  if (!no_mlp) {
    py::array w1a = as_array(w1, "w1");
    if (w1a.ndim() != 2 || w1a.shape(0) < 1)
      throw py::value_error("reasoner: w1 must have shape (H, d) with hidden width H >= 1 (H = 2d in edgevr)");
    p.H = w1a.shape(0);
  }
  const int64_t T = p.T, d = p.d, H = p.H, nV = p.n * p.V;
  const bool h = p.bf16;

  p.z = check(z, "z", "(T, d)", {T, d}, h);
  if (!no_mlp) {
    p.w1 = check(as_array(w1, "w1"), "w1", "(H, d)", {H, d}, h);
    p.b1 = check(as_array(b1, "b1"), "b1", "(H,)", {H}, h);
    p.w2 = check(as_array(w2, "w2"), "w2", "(H, H)", {H, H}, h);
    p.b2 = check(as_array(b2, "b2"), "b2", "(H,)", {H}, h);
    p.wp = check(as_array(wp, "wp"), "wp", "(d, H)", {d, H}, h);
    p.bp = check(as_array(bp, "bp"), "bp", "(d,)", {d}, h);
    p.wg = check(as_array(wg, "wg"), "wg", "(d, d)", {d, d}, h);
    p.bg = check(as_array(bg, "bg"), "bg", "(d,)", {d}, h);
  }
  p.wu = check(wu, "wu", "(n*V, d)", {nV, d}, h);
  p.bu = check(as_array(bu, "bu"), "bu", "(n*V,)", {nV}, h);
  p.patch_embeds = check(patch_embeds, "patch_embeds", "(P, V)", {p.P, p.V}, h);
  p.out = const_cast<void *>(check(out, "out", "(P, V)", {p.P, p.V}, h));
  if (!out.writeable()) throw py::value_error("reasoner: out must be writeable");

  check_index(patch_token, "patch_token", p.P, T, "T");
  check_index(patch_slot, "patch_slot", p.P, p.n, "n");
  if (patch_token.itemsize() != patch_slot.itemsize())
    throw py::type_error("reasoner: patch_token and patch_slot must have the same dtype (int32 or int64)");
  p.idx64 = patch_token.itemsize() == 8;
  p.patch_token = patch_token.data();
  p.patch_slot = patch_slot.data();
  return p;
}

#define REASONER_ARGS                                                                                               \
  const py::object &z, const py::object &w1, const py::object &b1, const py::object &w2, const py::object &b2,     \
      const py::object &wp, const py::object &bp, const py::object &wg, const py::object &bg, const py::object &wu, \
      const py::object &bu, const py::object &patch_token, const py::object &patch_slot, const py::object &patch_embeds
#define REASONER_NAMES                                                                                              \
  "z"_a, "w1"_a.none(true), "b1"_a.none(true), "w2"_a.none(true), "b2"_a.none(true), "wp"_a.none(true),           \
      "bp"_a.none(true), "wg"_a.none(true), "bg"_a.none(true), "wu"_a, "bu"_a, "patch_token"_a, "patch_slot"_a,    \
      "patch_embeds"_a

#ifdef EDGEVR_WITH_CUDA
void run(ReasonerParams p, int /*num_threads*/) {
  py::gil_scoped_release nogil;
  reasoner_forward_cuda_host(p);
}
#else
void run(ReasonerParams p, int num_threads) {
  p.num_threads = num_threads;
  py::gil_scoped_release nogil;
  reasoner_forward_cpu(p);
}
#endif

#ifdef EDGEVR_WITH_CUDA
py::array contiguous(const py::object &o) {
  py::array a = as_array(o, "array");
  if (!(a.flags() & py::array::c_style)) throw py::value_error("array must be C-contiguous");
  return a;
}
void to_device(const py::object &o, uintptr_t ptr) {
  const py::array a = contiguous(o);
  cuda_memcpy(reinterpret_cast<void *>(ptr), a.data(), a.nbytes());
}
void to_host(uintptr_t ptr, const py::object &o) {
  py::array a = contiguous(o);
  cuda_memcpy(a.mutable_data(), reinterpret_cast<const void *>(ptr), a.nbytes());
}
#endif

py::object fused_out(REASONER_ARGS, const py::object &out, bool no_mlp, int num_threads) {
  ReasonerParams p = make_params(z, w1, b1, w2, b2, wp, bp, wg, bg, wu, bu, patch_token, patch_slot, patch_embeds, out,
                                 no_mlp);
  if (p.P > 0) run(p, num_threads);
  return out;
}

py::object fused(REASONER_ARGS, bool no_mlp, int num_threads) {
  const py::array pe = as_array(patch_embeds, "patch_embeds");
  py::array out(pe.dtype(), std::vector<py::ssize_t>(pe.shape(), pe.shape() + pe.ndim()));
  return fused_out(z, w1, b1, w2, b2, wp, bp, wg, bg, wu, bu, patch_token, patch_slot, patch_embeds, out, no_mlp,
                   num_threads);
}

}  // namespace

PYBIND11_MODULE(EDGEVR_MODULE, m) {
  m.doc() = "edgevr fused visual-reasoner kernel: gated MLP -> unmerger -> scatter-add onto patch embeddings";
  m.def("reasoner_fused_out", &fused_out, REASONER_NAMES, "out"_a, py::kw_only(), "no_mlp"_a = false,
        "num_threads"_a = 0,
        "Write patch_embeds + reasoner(z) scattered by (patch_token, patch_slot) into `out` (P, V); returns out. "
        "In no_mlp mode r = z and w1..bg may be None. num_threads <= 0: omp_get_max_threads() (CPU only).");
  m.def("reasoner_fused", &fused, REASONER_NAMES, py::kw_only(), "no_mlp"_a = false, "num_threads"_a = 0,
        "Like reasoner_fused_out, returning a new (P, V) array.");
#ifdef EDGEVR_WITH_CUDA
  m.def("device_count", &cuda_device_count, "Number of visible CUDA devices (0 when there is no usable driver/GPU).");
  m.def("synchronize", &cuda_synchronize);
  m.def("malloc", [](size_t bytes) { return reinterpret_cast<uintptr_t>(cuda_malloc(bytes)); }, "bytes"_a);
  m.def("free", [](uintptr_t ptr) { cuda_free(reinterpret_cast<void *>(ptr)); }, "ptr"_a);
  m.def("to_device", &to_device, "array"_a, "ptr"_a, "Copy a C-contiguous array's bytes to device memory at ptr.");
  m.def("to_host", &to_host, "ptr"_a, "array"_a, "Fill the C-contiguous array from device memory at ptr.");
  m.def(
      "reasoner_fused_ptr",
      [](uintptr_t z, uintptr_t w1, uintptr_t b1, uintptr_t w2, uintptr_t b2, uintptr_t wp, uintptr_t bp, uintptr_t wg,
         uintptr_t bg, uintptr_t wu, uintptr_t bu, uintptr_t patch_token, uintptr_t patch_slot, uintptr_t patch_embeds,
         uintptr_t out, int64_t T, int64_t d, int64_t H, int64_t n, int64_t V, int64_t P, bool bf16, bool idx64, bool no_mlp,
         uintptr_t stream) {
        if (T < 1 || d < 1 || (H < 1 && !no_mlp) || n < 1 || V < 1 || P < 0) throw py::value_error("reasoner_fused_ptr: bad sizes");
        const auto c = [](uintptr_t v) { return reinterpret_cast<const void *>(v); };
        ReasonerParams p{c(z), c(w1), c(b1), c(w2), c(b2), c(wp), c(bp), c(wg), c(bg), c(wu), c(bu),
                         c(patch_token), c(patch_slot), c(patch_embeds), reinterpret_cast<void *>(out),
                         T, d, H, n, V, P, bf16, idx64, no_mlp, 0};
        if (P == 0) return;
        py::gil_scoped_release nogil;
        reasoner_forward_cuda(p, reinterpret_cast<void *>(stream));
      },
      "z"_a, "w1"_a, "b1"_a, "w2"_a, "b2"_a, "wp"_a, "bp"_a, "wg"_a, "bg"_a, "wu"_a, "bu"_a, "patch_token"_a,
      "patch_slot"_a, "patch_embeds"_a, "out"_a, py::kw_only(), "T"_a, "d"_a, "H"_a, "n"_a, "V"_a, "P"_a, "bf16"_a,
      "idx64"_a, "no_mlp"_a = false, "stream"_a = 0,
      "Device-pointer entry (ints from e.g. onnxruntime OrtValue.data_ptr()); enqueued on `stream` (0 = default). "
      "Indices are not range-checked on the host: an out-of-range patch gets a NaN row.");
#endif
}
