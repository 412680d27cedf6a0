// Velocity extrapolation into the air as one XLA FFI custom call per face component, for
// the CPU: jaxflip/extrapolate.py's `extrapolate_component` with all its layers in one
// call. XLA:CPU runs each layer as four to six loops over the whole face array (two padded
// copies, the neighbour sums, the fill), 12 thunks per component and call in 2D; at 3D
// 32^3 the two extrapolations of a substep were ~20 % of the step's thunk time
// (experiments/results/performance.md, section 29).
//
// Per layer, on every face i of a component (the XLA expression, operation for operation):
//   total_i = sum over the 2d axis neighbours j, in the order (axis 0 below, axis 0 above,
//             axis 1 below, ...), of (ok_j ? c_j : 0); neighbours outside the array add 0
//   count_i = the number of those neighbours that are ok
//   fill_i  = !ok_i and fillable_i and count_i > 0
//   c_i <- fill_i ? total_i / count_i : c_i,   ok_i <- ok_i or fill_i
// with ok = valid and not solid, fillable = not solid at the start. The sums are taken in
// XLA's order and the library is built with -ffp-contract=off, so the values are XLA's bit
// for bit. A face that is not ok adds an exact 0 whatever it holds (NaN, inf), as XLA's
// select does.
//
// Everything happens in place, in the output buffer (XLA aliases it with the input where
// it can), and touches only the rows near the liquid, which is what makes this cheaper
// than XLA's passes over the whole array:
// - One byte per face says when it became ok: 0 at the start, l in layer l (1, 2, ...),
//   kEmpty never (yet), kSolid never. In layer l a face is a source iff its byte is < l,
//   so a face filled in this layer is not read by its neighbours in this layer, and one
//   array of bytes serves every layer (no copy per layer).
// - Only faces that are not ok change within a layer, and only faces that were ok read,
//   so values are updated in place too: whatever order the faces of a layer are visited
//   in, every read sees the value it would have seen before the layer.
// - Per row (the last axis), the first layer in which it holds an ok face; a layer visits
//   a row only if it or one of its neighbouring rows held one before this layer, and if it
//   held a face to fill at the start.
// - With AVX2, a float row goes in chunks of 8 faces (`fill_chunk`); otherwise, and for
//   float64, face by face.
// Only values are computed here; jaxflip/native gives the call the derivative of the
// pure-JAX reference.
#include <algorithm>
#include <cstdint>
#include <cstring>
#include <type_traits>
#include <vector>

#ifdef __AVX2__
#include <immintrin.h>
#endif

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int kMaxDim = 3;
// The byte of a face that is not ok: to be filled (kEmpty) or never (kSolid). The bytes of
// ok faces are layer numbers, so at most kMaxLayers layers.
constexpr uint8_t kEmpty = 255, kSolid = 254;
constexpr int64_t kMaxLayers = 253;

// One face j of a row in layer `l`, scalar: v[k] and b[k] are neighbour k's value and byte
// rows (indexed by j), `own` and `own_flag` the row's values and bytes before this row was
// visited, value_out and flag_out where its results go. The sum starts with the first term
// itself: XLA adds the first window to zeros, and its simplifier removes that add (this
// matters only for -0). Returns whether the face was filled.
template <typename T, int N>
inline bool fill_face(int64_t j, uint8_t l, const T* const* v, const uint8_t* const* b,
                      const T* own, const uint8_t* own_flag, T* value_out,
                      uint8_t* flag_out) {
  const bool first_ok = b[0][j] < l;
  T total = first_ok ? v[0][j] : T(0);
  T count = first_ok ? T(1) : T(0);
  for (int k = 1; k < N; ++k) {
    const bool ok = b[k][j] < l;
    total = total + (ok ? v[k][j] : T(0));
    count = count + (ok ? T(1) : T(0));
  }
  const bool fill = (own_flag[j] == kEmpty) & (count > T(0));
  const T mean = total / (fill ? count : T(1));  // XLA's safe_count
  value_out[j] = fill ? mean : own[j];
  flag_out[j] = fill ? l : own_flag[j];
  return fill;
}

#ifdef __AVX2__
// Faces [j, j + kChunk) of a float row at once: `fill_face` lane by lane, with AVX2. An and
// with the ok mask is the select of an exact +0 (its bits are 0), and every arithmetic
// instruction is the scalar IEEE operation per lane, so the results are fill_face's.
constexpr int64_t kChunk = 8;

template <int N>
inline bool fill_chunk(int64_t j, uint8_t l, const float* const* v, const uint8_t* const* b,
                       const float* own, const uint8_t* own_flag, float* value_out,
                       uint8_t* flag_out) {
  const auto bytes = [](const uint8_t* p) {
    return _mm256_cvtepu8_epi32(_mm_loadl_epi64(reinterpret_cast<const __m128i*>(p)));
  };
  const __m256i layer = _mm256_set1_epi32(l);
  const __m256 zero = _mm256_setzero_ps(), one = _mm256_set1_ps(1.0f);
  __m256 ok = _mm256_castsi256_ps(_mm256_cmpgt_epi32(layer, bytes(b[0] + j)));
  __m256 total = _mm256_and_ps(ok, _mm256_loadu_ps(v[0] + j));
  __m256 count = _mm256_and_ps(ok, one);
  for (int k = 1; k < N; ++k) {
    ok = _mm256_castsi256_ps(_mm256_cmpgt_epi32(layer, bytes(b[k] + j)));
    total = _mm256_add_ps(total, _mm256_and_ps(ok, _mm256_loadu_ps(v[k] + j)));
    count = _mm256_add_ps(count, _mm256_and_ps(ok, one));
  }
  const __m256i flag = bytes(own_flag + j);
  const __m256 empty = _mm256_castsi256_ps(_mm256_cmpeq_epi32(flag, _mm256_set1_epi32(kEmpty)));
  const __m256 fill = _mm256_and_ps(empty, _mm256_cmp_ps(count, zero, _CMP_GT_OQ));
  const __m256 mean = _mm256_div_ps(total, _mm256_blendv_ps(one, count, fill));
  _mm256_storeu_ps(value_out + j, _mm256_blendv_ps(_mm256_loadu_ps(own + j), mean, fill));
  // The new bytes: byte 0 of each 32-bit lane, gathered into 8 bytes.
  const __m256i next = _mm256_blendv_epi8(flag, layer, _mm256_castps_si256(fill));
  const __m256i low_bytes = _mm256_shuffle_epi8(
      next, _mm256_setr_epi8(0, 4, 8, 12, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, 0,
                             4, 8, 12, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1));
  const __m128i packed = _mm_unpacklo_epi32(_mm256_castsi256_si128(low_bytes),
                                            _mm256_extracti128_si256(low_bytes, 1));
  _mm_storel_epi64(reinterpret_cast<__m128i*>(flag_out + j), packed);
  return _mm256_movemask_ps(fill) != 0;
}
#endif

// One layer `l` over a D-dimensional array of rows of n = dims[D - 1] faces, in place.
// first_ok[row]: the first layer before which the row held an ok face (kEmpty: none yet);
// updated for the rows that gain their first ok faces in this layer. open[row]: whether
// the row held a face to fill at the start (a row of liquid has none, and is not visited). outside_values and
// outside_flags: a row of zeros and one of kSolid, standing in for the rows outside the
// array. padded_values and padded_flags: scratch for n + 2 faces, whose two end faces hold
// 0 and kSolid.
//
// A visited row is first copied into the padded scratch, so that its faces' neighbours
// along the row (j - 1, j + 1) are the scratch's faces j and j + 2, with the halo beyond
// the ends. With AVX2, a float row's faces are then done in chunks of kChunk, the last
// chunk ending at face n (overlapping the one before it: a face done twice reads the same
// scratch and neighbour rows and writes the same result); otherwise face by face.
template <typename T, int D>
void layer(T* c, uint8_t* f, uint8_t* first_ok, const uint8_t* open, uint8_t l,
           const int64_t* dims,
           const int64_t* strides, const T* outside_values, const uint8_t* outside_flags,
           T* padded_values, uint8_t* padded_flags) {
  constexpr int N = 2 * D;
  const int64_t n = dims[D - 1];
  int64_t outer = 1;
  for (int k = 0; k < D - 1; ++k) outer *= dims[k];
  int64_t index[kMaxDim] = {0, 0, 0};  // the outer axes' indices of the current row
  for (int64_t row = 0; row < outer; ++row) {
    const int64_t base = row * n;
    // The neighbour rows in XLA's order: along the outer axes, below then above, axis by
    // axis; then the row itself shifted by one face, below then above.
    const T* v[N];
    const uint8_t* b[N];
    bool near = first_ok[row] < l;
    for (int k = 0; k < D - 1; ++k) {
      const int64_t rows_k = strides[k] / n;
      const bool below = index[k] > 0, above = index[k] + 1 < dims[k];
      v[2 * k] = below ? c + base - strides[k] : outside_values;
      b[2 * k] = below ? f + base - strides[k] : outside_flags;
      v[2 * k + 1] = above ? c + base + strides[k] : outside_values;
      b[2 * k + 1] = above ? f + base + strides[k] : outside_flags;
      near = near || (below && first_ok[row - rows_k] < l) ||
             (above && first_ok[row + rows_k] < l);
    }
    if (near && open[row]) {
      T* value = c + base;
      uint8_t* flag = f + base;
      std::memcpy(padded_values + 1, value, sizeof(T) * n);
      std::memcpy(padded_flags + 1, flag, n);
      v[N - 2] = padded_values;
      b[N - 2] = padded_flags;
      v[N - 1] = padded_values + 2;
      b[N - 1] = padded_flags + 2;
      const T* own = padded_values + 1;
      const uint8_t* own_flag = padded_flags + 1;
      bool filled = false;
      int64_t done = 0;  // faces [0, done) are done
#ifdef __AVX2__
      if (std::is_same_v<T, float> && n >= kChunk) {
        for (int64_t j = 0;; j = std::min(j + kChunk, n - kChunk)) {
          filled = fill_chunk<N>(j, l, reinterpret_cast<const float* const*>(v), b,
                                 reinterpret_cast<const float*>(own), own_flag,
                                 reinterpret_cast<float*>(value), flag) ||
                   filled;
          if (j == n - kChunk) break;
        }
        done = n;
      }
#endif
      for (int64_t j = done; j < n; ++j) {
        filled = fill_face<T, N>(j, l, v, b, own, own_flag, value, flag) || filled;
      }
      if (filled && first_ok[row] == kEmpty) first_ok[row] = l;
    }
    for (int k = D - 2; k >= 0; --k) {  // the next row's outer indices
      if (++index[k] < dims[k]) break;
      index[k] = 0;
    }
  }
}

template <ffi::DataType DT>
ffi::Error extrapolate_call(ffi::Buffer<DT> values, ffi::Buffer<ffi::PRED> valid,
                            ffi::Buffer<ffi::PRED> solid, ffi::Result<ffi::Buffer<DT>> out,
                            ffi::Result<ffi::Buffer<ffi::PRED>> valid_out, int64_t layers) {
  using T = ffi::NativeType<DT>;
  const auto dims = values.dimensions();
  const int dim = static_cast<int>(dims.size());
  if (dim < 1 || dim > kMaxDim) {
    return ffi::Error::InvalidArgument("extrapolation kernel: a 1D to 3D face array");
  }
  for (const auto* mask : {&valid, &solid}) {
    const auto m = mask->dimensions();
    if (m.size() != dims.size() || !std::equal(m.begin(), m.end(), dims.begin())) {
      return ffi::Error::InvalidArgument("extrapolation kernel: masks shaped like values");
    }
  }
  if (layers < 0 || layers > kMaxLayers) {
    return ffi::Error::InvalidArgument("extrapolation kernel: layers must be in [0, 253]");
  }
  int64_t shape[kMaxDim], strides[kMaxDim];
  int64_t size = 1;
  for (int k = dim - 1; k >= 0; --k) {
    shape[k] = dims[k];
    strides[k] = size;
    size *= dims[k];
  }
  // The valid mask after extrapolation, only where the caller asked for it (an empty
  // result otherwise: the step discards it).
  const bool with_valid = valid_out->element_count() != 0;
  if (with_valid && static_cast<int64_t>(valid_out->element_count()) != size) {
    return ffi::Error::InvalidArgument("extrapolation kernel: valid_out shaped like values");
  }
  if (size == 0) return ffi::Error::Success();
  T* c = out->typed_data();
  if (c != values.typed_data()) std::copy(values.typed_data(), values.typed_data() + size, c);
  const int64_t n = shape[dim - 1];
  const int64_t rows = size / n;

  // Per calling thread, reused from call to call (no page faults per call): the faces'
  // bytes, the rows' first layers and open marks, the outside rows and the padded row
  // (see `layer`).
  thread_local std::vector<uint8_t> bytes;
  thread_local std::vector<T> row_values;
  const size_t need = static_cast<size_t>(size + 2 * rows + 2 * (n + 2));
  if (bytes.size() < need) bytes.resize(need);
  if (row_values.size() < static_cast<size_t>(2 * (n + 2))) row_values.resize(2 * (n + 2));
  uint8_t* f = bytes.data();
  uint8_t* first_ok = f + size;
  uint8_t* open = first_ok + rows;
  uint8_t* outside_flags = open + rows;
  uint8_t* padded_flags = outside_flags + n + 2;
  T* outside_values = row_values.data();
  T* padded_values = outside_values + n + 2;
  std::fill(outside_flags, outside_flags + 2 * (n + 2), kSolid);
  std::fill(outside_values, outside_values + 2 * (n + 2), T(0));

  // The masks as bytes (XLA's PRED is one byte, 0 or 1), so that the pass over the faces
  // is plain byte arithmetic, which GCC vectorises (as bools it stayed scalar: it does not
  // vectorise their negation). Per face: solid 1 -> kSolid; else valid 1 -> 0, 0 -> kEmpty.
  const auto* __restrict ok = reinterpret_cast<const uint8_t*>(valid.typed_data());
  const auto* __restrict wall = reinterpret_cast<const uint8_t*>(solid.typed_data());
  uint8_t* __restrict bytes_out = f;
  for (int64_t r = 0; r < rows; ++r) {
    uint8_t any_source = 0, any_empty = 0;
    for (int64_t j = r * n; j < (r + 1) * n; ++j) {
      const uint8_t open_face = wall[j] ^ uint8_t{1};
      const uint8_t source = ok[j] & open_face;
      const uint8_t empty = open_face & (source ^ uint8_t{1});
      // kSolid - 254 * source + empty: 254 on a wall, 0 on a source, 255 on an empty face.
      bytes_out[j] = static_cast<uint8_t>(kSolid - 254 * source + empty);
      any_source |= source;
      any_empty |= empty;
    }
    first_ok[r] = any_source ? 0 : kEmpty;
    open[r] = any_empty;
  }
  for (int64_t l = 1; l <= layers; ++l) {
    const auto layer_l = static_cast<uint8_t>(l);
    if (dim == 1) {
      layer<T, 1>(c, f, first_ok, open, layer_l, shape, strides, outside_values, outside_flags,
                  padded_values, padded_flags);
    } else if (dim == 2) {
      layer<T, 2>(c, f, first_ok, open, layer_l, shape, strides, outside_values, outside_flags,
                  padded_values, padded_flags);
    } else {
      layer<T, 3>(c, f, first_ok, open, layer_l, shape, strides, outside_values, outside_flags,
                  padded_values, padded_flags);
    }
  }
  if (with_valid) {
    bool* result_valid = valid_out->typed_data();
    for (int64_t i = 0; i < size; ++i) result_valid[i] = f[i] < kSolid;
  }
  return ffi::Error::Success();
}

}  // namespace

#define JAXFLIP_EXTRAPOLATE(name, DT)                                        \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(name, extrapolate_call<DT>,                  \
                                ffi::Ffi::Bind()                             \
                                    .Arg<ffi::Buffer<DT>>()                  \
                                    .Arg<ffi::Buffer<ffi::PRED>>()           \
                                    .Arg<ffi::Buffer<ffi::PRED>>()           \
                                    .Ret<ffi::Buffer<DT>>()                  \
                                    .Ret<ffi::Buffer<ffi::PRED>>()           \
                                    .Attr<int64_t>("layers"));

JAXFLIP_EXTRAPOLATE(JaxflipExtrapolateF32, ffi::F32)
JAXFLIP_EXTRAPOLATE(JaxflipExtrapolateF64, ffi::F64)
