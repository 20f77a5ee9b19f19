// The host API of the fused reasoner op (Python binding): every argument is checked here, then the CPU
// (module _C) or CUDA (module _C_cuda, built with -DEDGEVR_WITH_CUDA) implementation runs. The math lives
// in reasoner_cpu.cpp / reasoner_cuda.cu behind reasoner.h, which also states the dtype contract.
//
// Two ways in, the same checks:
//   * arrays (buffer protocol, for numpy / the torch-free deploy runtime): fp32, or bf16 as 16-bit integer
//     bits (uint16/int16, or an ml_dtypes bfloat16 array); indices int32 or int64;
//   * raw addresses + sizes (for torch tensors, no copy): ReasonerPack.from_ptrs and ReasonerPack.run_ptr.
// A ReasonerPack holds one reasoner's weights, checked once: on CPU it keeps the arrays (or addresses) as
// they are, on CUDA the array constructor uploads them to the device once and frees them with the pack.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <cmath>
#include <memory>
#include <sstream>
#include <string>
#include <vector>

#include "reasoner.h"

namespace py = pybind11;
using namespace py::literals;

namespace {

#ifdef EDGEVR_WITH_CUDA
constexpr const char *kModule = "edgevr._C_cuda";
#else
constexpr const char *kModule = "edgevr._C";
#endif

[[noreturn]] void value_error(const std::string &m) { throw py::value_error(std::string("reasoner: ") + m); }
[[noreturn]] void type_error(const std::string &m) { throw py::type_error(std::string("reasoner: ") + m); }

bool is_f32(const py::array &a) { return a.dtype().kind() == 'f' && a.itemsize() == 4; }
bool is_bf16(const py::array &a) {
  const char k = a.dtype().kind();
  return a.itemsize() == 2 && (k == 'u' || k == 'i' || py::str(a.dtype()).cast<std::string>() == "bfloat16");
}
bool is_idx(const py::array &a) { return a.dtype().kind() == 'i' && (a.itemsize() == 4 || a.itemsize() == 8); }
bool is_i8(const py::array &a) { return a.dtype().kind() == 'i' && a.itemsize() == 1; }
std::string dtype_str(const py::array &a) { return py::str(a.dtype()).cast<std::string>(); }
const char *dtype_name(DType t) { return t == DType::bf16 ? "bf16 bits (uint16/int16)" : "float32"; }
// The I/O dtype of a pack: i8w packs take and give float32.
DType io_dtype(DType t) { return t == DType::i8w ? DType::f32 : t; }
constexpr const char *kInt8Io = "the I/O of an int8-weight pack";

std::string shape_str(const std::vector<int64_t> &s) {
  std::ostringstream o;
  o << "(";
  for (size_t i = 0; i < s.size(); ++i) o << (i ? ", " : "") << s[i];
  o << (s.size() == 1 ? ",)" : ")");
  return o.str();
}
std::vector<int64_t> shape_of(const py::array &a) { return {a.shape(), a.shape() + a.ndim()}; }

py::array as_array(const py::object &o, const char *name) {
  if (o.is_none()) value_error(std::string(name) + " is required (None given)");
  if (!py::isinstance<py::array>(o))
    type_error(std::string(name) + " must be a numpy array, got " + py::str(py::type::of(o)).cast<std::string>());
  return py::reinterpret_borrow<py::array>(o);
}

// A float array of shape `want` (spelled `sym` in the message, e.g. "(H, d)"), of dtype `t`, C-contiguous.
const void *check_float(const py::array &a, const char *name, const char *sym, const std::vector<int64_t> &want,
                        DType t, const char *like) {
  if (shape_of(a) != want)
    value_error(std::string(name) + " must have shape " + sym + " = " + shape_str(want) + ", got " +
                shape_str(shape_of(a)));
  if (t == DType::bf16 ? !is_bf16(a) : !is_f32(a))
    type_error(std::string(name) + " must be " + dtype_name(t) + " like " + like + ", got " + dtype_str(a));
  if (!(a.flags() & py::array::c_style))
    value_error(std::string(name) + " must be C-contiguous (use np.ascontiguousarray)");
  return a.data();
}

// An int8 matrix of shape `want`, C-contiguous (the weights of an i8w pack).
const void *check_i8(const py::array &a, const char *name, const char *sym, const std::vector<int64_t> &want) {
  if (shape_of(a) != want)
    value_error(std::string(name) + " must have shape " + sym + " = " + shape_str(want) + ", got " +
                shape_str(shape_of(a)));
  if (!is_i8(a)) type_error(std::string(name) + " must be int8 like wu, got " + dtype_str(a));
  if (!(a.flags() & py::array::c_style))
    value_error(std::string(name) + " must be C-contiguous (use np.ascontiguousarray)");
  return a.data();
}

// Indices must lie in [0, hi): checked on the host, so this only runs where the memory is host memory.
template <class I>
void check_range(const I *v, int64_t P, int64_t hi, const char *name, const char *hi_name) {
  for (int64_t i = 0; i < P; ++i)
    if (v[i] < 0 || v[i] >= hi)
      value_error(std::string(name) + "[" + std::to_string(i) + "] = " + std::to_string(int64_t(v[i])) +
                  " is out of range [0, " + hi_name + " = " + std::to_string(hi) + ")");
}
void check_range(const void *v, bool idx64, int64_t P, int64_t hi, const char *name, const char *hi_name) {
  if (idx64) check_range(static_cast<const int64_t *>(v), P, hi, name, hi_name);
  else check_range(static_cast<const int32_t *>(v), P, hi, name, hi_name);
}

// The pack: weights checked once. Shapes (nn.Linear layout): w1 (H, d), b1 (H,), w2 (H, H), b2 (H,),
// wp (d, H), bp (d,), wg (d, d), bg (d,), wu (nV, d), bu (nV,); no_mlp: only wu, bu (w1..bg may be None).
// int8 matrices (CPU only) come with `scales` = (s1 (H,), s2 (H,), sp (d,), sg (d,), su (nV,)), fp32, one per row
// (no_mlp: only su is read; the others may be None); the biases are then fp32.
struct Pack {
  ReasonerWeights w;
  std::vector<py::object> keep;  // the checked arrays (a CPU pack reads them in place)
  std::vector<void *> owned;     // device buffers a CUDA pack uploaded (freed with it)

  Pack() = default;
  Pack(const Pack &) = delete;
  Pack &operator=(const Pack &) = delete;
  ~Pack() {
#ifdef EDGEVR_WITH_CUDA
    for (void *ptr : owned) {
      try {
        cuda_free(ptr);
      } catch (...) {  // a destructor must not throw; the context may already be gone at exit
      }
    }
#endif
  }

  // `like` names where the dtype came from, for messages ("z" for the one-call functions, "wu" otherwise).
  static std::unique_ptr<Pack> from_arrays(const py::object &w1, const py::object &b1, const py::object &w2,
                                           const py::object &b2, const py::object &wp, const py::object &bp,
                                           const py::object &wg, const py::object &bg, const py::object &wu_o,
                                           const py::object &bu, bool no_mlp, const py::array *dtype_of,
                                           const char *like, const py::object &scales = py::none()) {
    auto pk = std::make_unique<Pack>();
    ReasonerWeights &w = pk->w;
    const py::array wu = as_array(wu_o, "wu");
    const py::array &src = dtype_of ? *dtype_of : wu;
    const bool i8 = !dtype_of && is_i8(wu);
    if (!i8 && !is_f32(src) && !is_bf16(src))
      type_error(std::string(like) + " must be float32, bf16 bits (uint16/int16) or int8 (with scales), got " +
                 dtype_str(src));
    if (i8 != !scales.is_none())
      value_error(i8 ? "int8 weights need scales=(s1, s2, sp, sg, su)" : "scales are for int8 weights only");
#ifdef EDGEVR_WITH_CUDA
    if (i8) type_error("int8 weights run on the CPU kernel only (edgevr._C)");
#endif
    w.dtype = i8 ? DType::i8w : is_bf16(src) ? DType::bf16 : DType::f32;
    w.no_mlp = no_mlp;
    if (wu.ndim() != 2) value_error("wu must have shape (n*V, d), got ndim " + std::to_string(wu.ndim()));
    w.nV = wu.shape(0), w.d = wu.shape(1);
    if (w.nV < 1 || w.d < 1) value_error("wu must have shape (n*V, d) with n*V >= 1 and d >= 1, got " +
                                         shape_str(shape_of(wu)));
    const int64_t d = w.d, nV = w.nV;
    // matrices (int8 in an i8w pack) and biases (always the I/O dtype)
    const auto take = [&](const py::object &o, const char *name, const char *sym, std::vector<int64_t> shape,
                          const void **dst, bool matrix) {
      const py::array a = as_array(o, name);
      *dst = matrix && i8 ? check_i8(a, name, sym, shape)
                          : check_float(a, name, sym, shape, io_dtype(w.dtype), i8 ? kInt8Io : like);
      pk->keep.push_back(a);
    };
    py::tuple sc;
    if (i8) {
      if (!py::isinstance<py::tuple>(scales) && !py::isinstance<py::list>(scales))
        type_error("scales must be a tuple (s1, s2, sp, sg, su)");
      sc = py::tuple(scales);
      if (sc.size() != 5) value_error("scales must be 5 arrays (s1, s2, sp, sg, su), got " + std::to_string(sc.size()));
    }
    const auto scale = [&](int i, const char *name, const char *sym, int64_t rows, const float **dst) {
      const py::array a = as_array(sc[i], name);
      *dst = static_cast<const float *>(check_float(a, name, sym, {rows}, DType::f32, "the biases"));
      const float *v = *dst;
      for (int64_t r = 0; r < rows; ++r)
        if (!(std::isfinite(v[r]) && v[r] >= 0.0f))
          value_error(std::string(name) + "[" + std::to_string(r) + "] must be finite and >= 0");
      pk->keep.push_back(a);
    };
    if (!no_mlp) {
      const py::array w1a = as_array(w1, "w1");
      if (w1a.ndim() != 2 || w1a.shape(0) < 1)
        value_error("w1 must have shape (H, d) with hidden width H >= 1 (H = 2d in edgevr), got " +
                    shape_str(shape_of(w1a)));
      w.H = w1a.shape(0);
      const int64_t H = w.H;
      take(w1, "w1", "(H, d)", {H, d}, &w.w1, true);
      take(b1, "b1", "(H,)", {H}, &w.b1, false);
      take(w2, "w2", "(H, H)", {H, H}, &w.w2, true);
      take(b2, "b2", "(H,)", {H}, &w.b2, false);
      take(wp, "wp", "(d, H)", {d, H}, &w.wp, true);
      take(bp, "bp", "(d,)", {d}, &w.bp, false);
      take(wg, "wg", "(d, d)", {d, d}, &w.wg, true);
      take(bg, "bg", "(d,)", {d}, &w.bg, false);
      if (i8) {
        scale(0, "s1", "(H,)", H, &w.s1);
        scale(1, "s2", "(H,)", H, &w.s2);
        scale(2, "sp", "(d,)", d, &w.sp);
        scale(3, "sg", "(d,)", d, &w.sg);
      }
    }
    take(wu, "wu", "(n*V, d)", {nV, d}, &w.wu, true);
    take(bu, "bu", "(n*V,)", {nV}, &w.bu, false);
    if (i8) scale(4, "su", "(n*V,)", nV, &w.su);
    return pk;
  }

  // CUDA: copy the checked arrays to the device once; the pack owns the copies and drops the arrays.
  void upload() {
#ifdef EDGEVR_WITH_CUDA
    const void **dst[] = {&w.w1, &w.b1, &w.w2, &w.b2, &w.wp, &w.bp, &w.wg, &w.bg, &w.wu, &w.bu};
    for (const void **f : dst) {
      if (*f == nullptr) continue;
      for (const py::object &o : keep) {
        const py::array a = py::reinterpret_borrow<py::array>(o);
        if (a.data() != *f) continue;
        void *dev = cuda_malloc(size_t(a.nbytes()));
        owned.push_back(dev);
        cuda_memcpy(dev, a.data(), size_t(a.nbytes()));
        *f = dev;
        break;
      }
    }
    keep.clear();
#endif
  }

  // Borrowed addresses (host for _C, device for _C_cuda); the caller keeps the memory alive and unchanged.
  static std::unique_ptr<Pack> from_ptrs(uintptr_t w1, uintptr_t b1, uintptr_t w2, uintptr_t b2, uintptr_t wp,
                                         uintptr_t bp, uintptr_t wg, uintptr_t bg, uintptr_t wu, uintptr_t bu,
                                         int64_t d, int64_t H, int64_t nV, bool bf16, bool no_mlp) {
    if (d < 1 || nV < 1 || (!no_mlp && H < 1))
      value_error("from_ptrs: need d >= 1, nV >= 1 and (unless no_mlp) H >= 1; got d=" + std::to_string(d) +
                  ", H=" + std::to_string(H) + ", nV=" + std::to_string(nV));
    auto pk = std::make_unique<Pack>();
    ReasonerWeights &w = pk->w;
    const auto c = [](uintptr_t v) { return reinterpret_cast<const void *>(v); };
    w.d = d, w.H = no_mlp ? 0 : H, w.nV = nV, w.dtype = bf16 ? DType::bf16 : DType::f32, w.no_mlp = no_mlp;
    std::vector<std::pair<const char *, uintptr_t>> need{{"wu", wu}, {"bu", bu}};
    if (!no_mlp) {
      w.w1 = c(w1), w.b1 = c(b1), w.w2 = c(w2), w.b2 = c(b2), w.wp = c(wp), w.bp = c(bp), w.wg = c(wg), w.bg = c(bg);
      need.insert(need.end(), {{"w1", w1}, {"b1", b1}, {"w2", w2}, {"b2", b2}, {"wp", wp}, {"bp", bp},
                               {"wg", wg}, {"bg", bg}});
    }
    w.wu = c(wu), w.bu = c(bu);
    for (auto &[name, v] : need)
      if (v == 0) value_error(std::string("from_ptrs: ") + name + " is a null address");
    return pk;
  }

  // The call's sizes against the pack: n = nV / V slots per token.
  int64_t slots(int64_t V) const {
    if (V < 1) value_error("V = patch_embeds.shape[1] must be >= 1");
    if (w.nV % V != 0)
      value_error("wu.shape[0] = " + std::to_string(w.nV) + " must be a positive multiple of V = " +
                  "patch_embeds.shape[1] = " + std::to_string(V));
    return w.nV / V;
  }

  // Arrays: z (T, d), patch_token (P,), patch_slot (P,), patch_embeds (P, V), out (P, V) (None: a new array,
  // returned through out_o). Everything is checked, index ranges included, before anything runs.
  ReasonerInputs check_inputs(const py::object &z_o, const py::object &tok_o, const py::object &slot_o,
                              const py::object &pe_o, py::object &out_o, const char *like) const {
    const py::array z = as_array(z_o, "z"), tok = as_array(tok_o, "patch_token");
    const py::array slot = as_array(slot_o, "patch_slot"), pe = as_array(pe_o, "patch_embeds");
    if (z.ndim() != 2) value_error("z must have shape (T, d), got ndim " + std::to_string(z.ndim()));
    if (pe.ndim() != 2) value_error("patch_embeds must have shape (P, V), got ndim " + std::to_string(pe.ndim()));
    ReasonerInputs in;
    in.T = z.shape(0), in.P = pe.shape(0), in.V = pe.shape(1);
    const int64_t n = slots(in.V);
    in.z = check_float(z, "z", "(T, d)", {in.T, w.d}, io_dtype(w.dtype), like);
    in.patch_embeds = check_float(pe, "patch_embeds", "(P, V)", {in.P, in.V}, io_dtype(w.dtype), like);
    if (out_o.is_none()) out_o = py::array(pe.dtype(), std::vector<py::ssize_t>{py::ssize_t(in.P), py::ssize_t(in.V)});
    const py::array out = as_array(out_o, "out");
    in.out = const_cast<void *>(check_float(out, "out", "(P, V)", {in.P, in.V}, io_dtype(w.dtype), like));
    if (!out.writeable()) value_error("out must be writeable");
    for (auto [a, name] : {std::pair{&tok, "patch_token"}, std::pair{&slot, "patch_slot"}}) {
      if (!is_idx(*a)) type_error(std::string(name) + " must be int32 or int64, got " + dtype_str(*a));
      if (a->ndim() != 1 || a->shape(0) != in.P)
        value_error(std::string(name) + " must have shape (P,) = " + shape_str({in.P}) + ", got " +
                    shape_str(shape_of(*a)));
      if (!(a->flags() & py::array::c_style)) value_error(std::string(name) + " must be C-contiguous");
    }
    if (tok.itemsize() != slot.itemsize())
      type_error("patch_token and patch_slot must have the same dtype (int32 or int64)");
    in.idx64 = tok.itemsize() == 8;
    in.patch_token = tok.data(), in.patch_slot = slot.data();
    check_range(in.patch_token, in.idx64, in.P, in.T, "patch_token", "T");
    check_range(in.patch_slot, in.idx64, in.P, n, "patch_slot", "n");
    return in;
  }

  // Host arrays in and out; the weights wherever the pack keeps them.
  void run_checked(const ReasonerInputs &in, int num_threads) const {
    if (in.P == 0) return;
    py::gil_scoped_release nogil;
#ifdef EDGEVR_WITH_CUDA
    (void)num_threads;
    reasoner_forward_cuda_host_inputs(w, in);
#else
    reasoner_forward_cpu(w, in, num_threads);
#endif
  }

  py::object run(const py::object &z, const py::object &tok, const py::object &slot, const py::object &pe,
                 py::object out, int num_threads) const {
    const ReasonerInputs in = check_inputs(z, tok, slot, pe, out, w.dtype == DType::i8w ? kInt8Io : "the weights");
    run_checked(in, num_threads);
    return out;
  }

  // Addresses (host for _C, device for _C_cuda), all C-contiguous: z (T, d), patch_token (P,),
  // patch_slot (P,) (int64 if idx64 else int32), patch_embeds (P, V), out (P, V), in the pack's dtype.
  void run_ptr(uintptr_t z, uintptr_t tok, uintptr_t slot, uintptr_t pe, uintptr_t out, int64_t T, int64_t P,
               int64_t V, bool idx64, int num_threads, uintptr_t stream) const {
    if (T < 0 || P < 0) value_error("run_ptr: T and P must be >= 0");
    const int64_t n = slots(V);
    if (P == 0) return;
    if (T == 0) value_error("run_ptr: P > 0 patches need T >= 1 tokens");
    if (!z || !tok || !slot || !pe || !out) value_error("run_ptr: null address");
    ReasonerInputs in;
    const auto c = [](uintptr_t v) { return reinterpret_cast<const void *>(v); };
    in.z = c(z), in.patch_token = c(tok), in.patch_slot = c(slot), in.patch_embeds = c(pe);
    in.out = reinterpret_cast<void *>(out), in.T = T, in.P = P, in.V = V, in.idx64 = idx64;
#ifdef EDGEVR_WITH_CUDA
    (void)num_threads, (void)n;  // device memory: indices are not range-checked here (a bad one gives NaN)
    py::gil_scoped_release nogil;
    reasoner_forward_cuda(w, in, reinterpret_cast<void *>(stream));
#else
    (void)stream;
    check_range(in.patch_token, idx64, P, T, "patch_token", "T");
    check_range(in.patch_slot, idx64, P, n, "patch_slot", "n");
    py::gil_scoped_release nogil;
    reasoner_forward_cpu(w, in, num_threads);
#endif
  }
};

#define WEIGHT_ARGS                                                                                             \
  const py::object &w1, const py::object &b1, const py::object &w2, const py::object &b2, const py::object &wp, \
      const py::object &bp, const py::object &wg, const py::object &bg, const py::object &wu, const py::object &bu
#define WEIGHT_NAMES                                                                                            \
  "w1"_a.none(true), "b1"_a.none(true), "w2"_a.none(true), "b2"_a.none(true), "wp"_a.none(true),              \
      "bp"_a.none(true), "wg"_a.none(true), "bg"_a.none(true), "wu"_a, "bu"_a

// One call with the weights as arrays: a temporary pack (on CUDA: uploaded for this call only).
py::object fused_out(const py::object &z, WEIGHT_ARGS, const py::object &tok, const py::object &slot,
                     const py::object &pe, const py::object &out, bool no_mlp, int num_threads) {
  const py::array za = as_array(z, "z");
  const auto pk = Pack::from_arrays(w1, b1, w2, b2, wp, bp, wg, bg, wu, bu, no_mlp, &za, "z");
  py::object o = out;
  const ReasonerInputs in = pk->check_inputs(z, tok, slot, pe, o, "z");
  pk->upload();  // CUDA: after every check, so bad input is a ValueError/TypeError even without a GPU
  pk->run_checked(in, num_threads);
  return o;
}

}  // namespace

#ifndef EDGEVR_WITH_CUDA
void register_decode(py::module_ &m);  // csrc/decode_api.cpp: the hand-fused decode step (CPU only)
#endif

PYBIND11_MODULE(EDGEVR_MODULE, m) {
  m.doc() = "edgevr fused visual-reasoner kernel: gated MLP -> unmerger -> scatter-add onto patch embeddings";
  py::class_<Pack>(m, "ReasonerPack",
                   "One reasoner's weights, checked once. CPU: the arrays are kept and read in place. CUDA: the "
                   "array constructor uploads them once; from_ptrs borrows device memory.")
      .def(py::init([](WEIGHT_ARGS, bool no_mlp, const py::object &scales) {
             auto pk = Pack::from_arrays(w1, b1, w2, b2, wp, bp, wg, bg, wu, bu, no_mlp, nullptr, "wu", scales);
             pk->upload();
             return pk;
           }),
           WEIGHT_NAMES, py::kw_only(), "no_mlp"_a = false, "scales"_a = py::none())
      .def_static("from_ptrs", &Pack::from_ptrs, "w1"_a, "b1"_a, "w2"_a, "b2"_a, "wp"_a, "bp"_a, "wg"_a, "bg"_a,
                  "wu"_a, "bu"_a, py::kw_only(), "d"_a, "H"_a, "nV"_a, "bf16"_a, "no_mlp"_a = false,
                  "Borrow weights at these addresses (host for _C, device for _C_cuda; 0 for unused MLP weights "
                  "when no_mlp). The caller keeps the memory alive and unchanged while the pack is used.")
      .def("run", &Pack::run, "z"_a, "patch_token"_a, "patch_slot"_a, "patch_embeds"_a, "out"_a = py::none(),
           py::kw_only(), "num_threads"_a = 0,
           "patch_embeds + hint for host arrays; writes `out` (P, V) if given, else returns a new array. "
           "num_threads <= 0: omp_get_max_threads() (CPU only).")
      .def("run_ptr", &Pack::run_ptr, "z"_a, "patch_token"_a, "patch_slot"_a, "patch_embeds"_a, "out"_a,
           py::kw_only(), "T"_a, "P"_a, "V"_a, "idx64"_a, "num_threads"_a = 0, "stream"_a = 0,
           "The same on addresses (host for _C, device for _C_cuda, enqueued on `stream` there). On CPU the "
           "indices are range-checked; on CUDA an out-of-range patch gets a NaN row.")
      .def_property_readonly("d", [](const Pack &p) { return p.w.d; })
      .def_property_readonly("H", [](const Pack &p) { return p.w.H; })
      .def_property_readonly("nV", [](const Pack &p) { return p.w.nV; })
      .def_property_readonly("bf16", [](const Pack &p) { return p.w.dtype == DType::bf16; })
      .def_property_readonly("int8", [](const Pack &p) { return p.w.dtype == DType::i8w; })
      .def_property_readonly("no_mlp", [](const Pack &p) { return p.w.no_mlp; })
      .def_property_readonly("device_bytes", [](const Pack &p) {
        (void)p;
        size_t b = 0;
#ifdef EDGEVR_WITH_CUDA
        const int64_t e = p.w.dtype == DType::bf16 ? 2 : 4, d = p.w.d, H = p.w.H, nV = p.w.nV;
        if (!p.owned.empty()) b = size_t(e * (H * d + H + H * H + H + d * H + d + d * d + d + nV * d + nV));
#endif
        return b;
      }, "Bytes of device memory the pack owns (0 for a CPU pack or a borrowed one).");
  m.def("reasoner_fused_out", &fused_out, "z"_a, WEIGHT_NAMES, "patch_token"_a, "patch_slot"_a, "patch_embeds"_a,
        "out"_a, py::kw_only(), "no_mlp"_a = false, "num_threads"_a = 0,
        "Write patch_embeds + reasoner(z) scattered by (patch_token, patch_slot) into `out` (P, V); returns out. "
        "In no_mlp mode r = z and w1..bg may be None. One call: on CUDA the weights are uploaded for this call "
        "only (use ReasonerPack to upload once).");
  m.def(
      "reasoner_fused",
      [](const py::object &z, WEIGHT_ARGS, const py::object &tok, const py::object &slot, const py::object &pe,
         bool no_mlp, int num_threads) {
        return fused_out(z, w1, b1, w2, b2, wp, bp, wg, bg, wu, bu, tok, slot, pe, py::none(), no_mlp, num_threads);
      },
      "z"_a, WEIGHT_NAMES, "patch_token"_a, "patch_slot"_a, "patch_embeds"_a, py::kw_only(), "no_mlp"_a = false,
      "num_threads"_a = 0, "Like reasoner_fused_out, returning a new (P, V) array.");
  m.attr("MODULE") = kModule;
#ifndef EDGEVR_WITH_CUDA
  m.def("load_blas", &cpu_blas_load, "path"_a,
        "Load OpenBLAS (scipy-openblas32's libscipy_openblas.so) for the CPU kernel; '' on success, else why not.");
  m.def("blas_config", &cpu_blas_config, "OpenBLAS's build string ('' when not loaded).");
  m.def("blas_ready", &cpu_blas_ready);
  register_decode(m);
#endif
#ifdef EDGEVR_WITH_CUDA
  m.def("device_count", &cuda_device_count, "Number of visible CUDA devices (0 when there is no usable driver/GPU).");
  m.def("synchronize", &cuda_synchronize);
  m.def("malloc", [](size_t bytes) { return reinterpret_cast<uintptr_t>(cuda_malloc(bytes)); }, "bytes"_a);
  m.def("free", [](uintptr_t ptr) { cuda_free(reinterpret_cast<void *>(ptr)); }, "ptr"_a);
  m.def("to_device", [](const py::object &o, uintptr_t ptr) {
        const py::array a = as_array(o, "array");
        if (!(a.flags() & py::array::c_style)) value_error("to_device: array must be C-contiguous");
        cuda_memcpy(reinterpret_cast<void *>(ptr), a.data(), size_t(a.nbytes()));
      }, "array"_a, "ptr"_a, "Copy a C-contiguous array's bytes to device memory at ptr.");
  m.def("to_host", [](uintptr_t ptr, const py::object &o) {
        py::array a = as_array(o, "array");
        if (!(a.flags() & py::array::c_style) || !a.writeable()) value_error("to_host: array must be C-contiguous and writeable");
        cuda_memcpy(a.mutable_data(), reinterpret_cast<const void *>(ptr), size_t(a.nbytes()));
      }, "ptr"_a, "array"_a, "Fill the C-contiguous array from device memory at ptr.");
#endif
}
