// Hat-kernel (bi/trilinear) splat of per-point values onto a lattice, and interpolation of a
// lattice field at points: XLA FFI custom calls for the CPU. They compute what
// jaxflip/grid.py's `hat_stencil` followed by `scatter` or `gather` computes, in one pass
// over the points (on two threads for large inputs), without the 2^d index and weight
// arrays that XLA materialises for its 2^d scatter-add and gather loops.
//
// Lattice coordinates follow grid.py, in the points' precision T:
//   s_k = clip((x_k - origin_k) / dx - offset_k, 0, n_k - 1),
//   b_k = min(floor(s_k), n_k - 2),  f_k = s_k - b_k,
// and corner c (bit k set: the upper node along k) has weight prod_k (c_k ? f_k : 1 - f_k).
// Only values are computed here; jaxflip/native.py gives the call the derivative of the
// pure-JAX reference.
#include <cstdint>
#include <system_error>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

struct Lattice {
  int64_t n[3];
  int64_t stride[3];
  int64_t nodes;
};

// The stencil of one point: 2^d node indices and weights.
template <typename T, int D>
struct Stencil {
  int64_t index[1 << D];
  T weight[1 << D];
};

template <typename T, int D>
inline void point_stencil(const T* x, const T* origin, T dx, const T* offset,
                          const Lattice& lat, Stencil<T, D>* st) {
  int64_t base = 0;
  T f[D];
  for (int k = 0; k < D; ++k) {
    T s = (x[k] - origin[k]) / dx - offset[k];
    const T top = static_cast<T>(lat.n[k] - 1);
    // Written so that NaN lands on 0 (both comparisons false): every index stays in bounds.
    s = s > T(0) ? s : T(0);
    s = s < top ? s : top;
    // s >= 0, so truncation is floor (std::floor is a libm call without SSE4.1).
    int64_t b = static_cast<int64_t>(s);
    b = b < lat.n[k] - 2 ? b : lat.n[k] - 2;
    f[k] = s - static_cast<T>(b);
    base += b * lat.stride[k];
  }
  for (int c = 0; c < (1 << D); ++c) {
    int64_t index = base;
    T w = T(1);
    for (int k = 0; k < D; ++k) {
      const bool upper = (c >> (D - 1 - k)) & 1;  // itertools.product order: axis 0 slowest
      index += upper ? lat.stride[k] : 0;
      const T factor = upper ? f[k] : T(1) - f[k];
      w = k == 0 ? factor : w * factor;
    }
    st->index[c] = index;
    st->weight[c] = w;
  }
}

// The same stencils for up to kBlock consecutive points, corner-major, computed in
// branch-free loops over the points that the compiler vectorises. The splat, whose cost is
// mostly this arithmetic, measured ~20 % faster with it (3D 64^3); the gather, whose loads
// overlap the arithmetic of the next point, ~40 % slower, so it keeps `point_stencil`.
constexpr int kBlock = 64;

template <typename T, int D>
struct Block {
  int64_t index[1 << D][kBlock];
  T weight[1 << D][kBlock];
};

template <typename T, int D>
inline void block_stencil(const T* __restrict x, int count, const T* origin, T dx,
                          const T* offset, const Lattice& lat, Block<T, D>* __restrict st) {
  T f[D][kBlock];
  int64_t base[kBlock];
  for (int p = 0; p < count; ++p) base[p] = 0;
  for (int k = 0; k < D; ++k) {
    const T top = static_cast<T>(lat.n[k] - 1);
    const int64_t top_base = lat.n[k] - 2;
    for (int p = 0; p < count; ++p) {
      T s = (x[p * D + k] - origin[k]) / dx - offset[k];
      // Written so that NaN lands on 0 (both comparisons false): every index stays in
      // bounds.
      s = s > T(0) ? s : T(0);
      s = s < top ? s : top;
      // s >= 0, so truncation is floor.
      int64_t b = static_cast<int64_t>(s);
      b = b < top_base ? b : top_base;
      f[k][p] = s - static_cast<T>(b);
      base[p] += b * lat.stride[k];
    }
  }
  for (int c = 0; c < (1 << D); ++c) {
    int64_t shift = 0;
    for (int k = 0; k < D; ++k) {
      shift += ((c >> (D - 1 - k)) & 1) ? lat.stride[k] : 0;  // itertools.product order
    }
    for (int p = 0; p < count; ++p) st->index[c][p] = base[p] + shift;
    for (int p = 0; p < count; ++p) {
      T w = T(1);
      for (int k = 0; k < D; ++k) {
        const T factor = ((c >> (D - 1 - k)) & 1) ? f[k][p] : T(1) - f[k][p];
        w = k == 0 ? factor : w * factor;
      }
      st->weight[c][p] = w;
    }
  }
}

constexpr int64_t kMinPointsPerThread = 32768;

// Adds the points [begin, end) into `out` ([nodes, C], already initialised). C is a
// template argument so that a point's values stay in registers.
template <typename T, int D, int C>
void splat_range(const T* __restrict x, const T* __restrict values, int64_t begin,
                 int64_t end, const T* origin, T dx, const T* offset, const Lattice& lat,
                 T* __restrict out) {
  Block<T, D> st;
  for (int64_t first = begin; first < end; first += kBlock) {
    const int count = static_cast<int>(end - first < kBlock ? end - first : kBlock);
    block_stencil<T, D>(x + first * D, count, origin, dx, offset, lat, &st);
    for (int p = 0; p < count; ++p) {
      const T* v = values + (first + p) * C;
      for (int c = 0; c < (1 << D); ++c) {
        T* node = out + st.index[c][p] * C;
        for (int j = 0; j < C; ++j) node[j] += st.weight[c][p] * v[j];
      }
    }
  }
}

// Large inputs: the two halves of the points go to two threads and two buffers, summed at
// the end (the scatter's read-modify-writes would race in one buffer); below ~64k points
// a thread start (~50 us) and the extra buffer are not worth it.
template <typename T, int D, int C>
void splat_rows(const T* x, const T* values, int64_t points, const T* origin, T dx,
                const T* offset, const Lattice& lat, T* out) {
  const int64_t size = lat.nodes * C;
  for (int64_t i = 0; i < size; ++i) out[i] = T(0);
  if (points < 2 * kMinPointsPerThread) {
    splat_range<T, D, C>(x, values, 0, points, origin, dx, offset, lat, out);
    return;
  }
  const int64_t half = points / 2;
  std::vector<T> second(static_cast<size_t>(size), T(0));
  std::thread worker;
  try {
    worker = std::thread([&] {
      splat_range<T, D, C>(x, values, half, points, origin, dx, offset, lat, second.data());
    });
  } catch (const std::system_error&) {  // no thread to be had: all points on this one
    splat_range<T, D, C>(x, values, 0, points, origin, dx, offset, lat, out);
    return;
  }
  splat_range<T, D, C>(x, values, 0, half, origin, dx, offset, lat, out);
  worker.join();
  for (int64_t i = 0; i < size; ++i) out[i] += second[i];
}

// Interpolation, the transpose of the splat: out[p] = sum_c w_pc field[node_pc], summed over
// the corners in grid.gather's order. The per-point sums stay in registers (accumulating
// through `out`, which the compiler must assume may alias `field`, chains every corner
// through a store and a reload).
template <typename T, int D, int C>
void gather_range(const T* __restrict x, const T* __restrict field, int64_t begin,
                  int64_t end, const T* origin, T dx, const T* offset, const Lattice& lat,
                  T* __restrict out) {
  Stencil<T, D> st;
  for (int64_t p = begin; p < end; ++p) {
    point_stencil<T, D>(x + p * D, origin, dx, offset, lat, &st);
    T sum[C];
    for (int j = 0; j < C; ++j) sum[j] = T(0);
    for (int c = 0; c < (1 << D); ++c) {
      const T* node = field + st.index[c] * C;
      for (int j = 0; j < C; ++j) sum[j] += st.weight[c] * node[j];
    }
    for (int j = 0; j < C; ++j) out[p * C + j] = sum[j];
  }
}

// Points are independent here, so two threads take one half each.
template <typename T, int D, int C>
void gather_rows(const T* x, const T* field, int64_t points, const T* origin, T dx,
                 const T* offset, const Lattice& lat, T* out) {
  if (points < 2 * kMinPointsPerThread) {
    gather_range<T, D, C>(x, field, 0, points, origin, dx, offset, lat, out);
    return;
  }
  const int64_t half = points / 2;
  std::thread worker;
  try {
    worker = std::thread(
        [&] { gather_range<T, D, C>(x, field, half, points, origin, dx, offset, lat, out); });
  } catch (const std::system_error&) {  // no thread to be had: all points on this one
    gather_range<T, D, C>(x, field, 0, points, origin, dx, offset, lat, out);
    return;
  }
  gather_range<T, D, C>(x, field, 0, half, origin, dx, offset, lat, out);
  worker.join();
}

// Dispatch on the channel count, which the loops take as a template argument.
template <typename T, int D, bool kSplat>
ffi::Error run(const T* x, const T* data, int64_t points, int64_t channels, const T* origin,
               T dx, const T* offset, const Lattice& lat, T* out) {
  switch (channels) {
#define JAXFLIP_CHANNELS(C)                                                          \
  case C:                                                                            \
    if (kSplat) splat_rows<T, D, C>(x, data, points, origin, dx, offset, lat, out);  \
    else gather_rows<T, D, C>(x, data, points, origin, dx, offset, lat, out);        \
    return ffi::Error::Success();
    JAXFLIP_CHANNELS(1)
    JAXFLIP_CHANNELS(2)
    JAXFLIP_CHANNELS(3)
    JAXFLIP_CHANNELS(4)
#undef JAXFLIP_CHANNELS
    default:
      return ffi::Error::InvalidArgument("hat kernel: 1 to 4 channels");
  }
}

// kSplat: data are per-point values [N, C], the result is per node [nodes, C].
// Otherwise: data is a lattice field [nodes, C], the result per point [N, C].
template <ffi::DataType DT, bool kSplat>
ffi::Error hat_call(ffi::Buffer<DT> x, ffi::Buffer<DT> data, ffi::Result<ffi::Buffer<DT>> out,
                    ffi::Span<const int64_t> shape, ffi::Span<const double> origin,
                    ffi::Span<const double> offset, double dx) {
  using T = ffi::NativeType<DT>;
  const auto x_dims = x.dimensions();
  const auto d_dims = data.dimensions();
  const auto o_dims = out->dimensions();
  if (x_dims.size() != 2 || d_dims.size() != 2 || o_dims.size() != 2) {
    return ffi::Error::InvalidArgument("hat kernel: x, data and result must be 2D");
  }
  const int dim = static_cast<int>(x_dims[1]);
  if ((dim != 2 && dim != 3) || static_cast<int>(shape.size()) != dim ||
      static_cast<int>(origin.size()) != dim || static_cast<int>(offset.size()) != dim) {
    return ffi::Error::InvalidArgument("hat kernel: d must be 2 or 3 with d-entry attributes");
  }
  Lattice lat;
  lat.nodes = 1;
  for (int k = dim - 1; k >= 0; --k) {
    if (shape[k] < 2) return ffi::Error::InvalidArgument("hat kernel: >= 2 nodes per axis");
    lat.n[k] = shape[k];
    lat.stride[k] = lat.nodes;
    lat.nodes *= shape[k];
  }
  const int64_t points = x_dims[0];
  const int64_t data_rows = kSplat ? points : lat.nodes;
  const int64_t out_rows = kSplat ? lat.nodes : points;
  if (d_dims[0] != data_rows || o_dims[0] != out_rows || o_dims[1] != d_dims[1]) {
    return ffi::Error::InvalidArgument("hat kernel: data or result rows do not match");
  }
  T o[3], off[3];
  for (int k = 0; k < dim; ++k) {
    o[k] = static_cast<T>(origin[k]);
    off[k] = static_cast<T>(offset[k]);
  }
  const T h = static_cast<T>(dx);
  const int64_t channels = d_dims[1];
  return dim == 2 ? run<T, 2, kSplat>(x.typed_data(), data.typed_data(), points, channels, o,
                                      h, off, lat, out->typed_data())
                  : run<T, 3, kSplat>(x.typed_data(), data.typed_data(), points, channels, o,
                                      h, off, lat, out->typed_data());
}

}  // namespace

// One handler per operation and precision, all with the same binding.
#define JAXFLIP_HAT_HANDLER(name, DT, kSplat)                                \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(name, (hat_call<DT, kSplat>),                \
                                ffi::Ffi::Bind()                             \
                                    .Arg<ffi::Buffer<DT>>()                  \
                                    .Arg<ffi::Buffer<DT>>()                  \
                                    .Ret<ffi::Buffer<DT>>()                  \
                                    .Attr<ffi::Span<const int64_t>>("shape") \
                                    .Attr<ffi::Span<const double>>("origin") \
                                    .Attr<ffi::Span<const double>>("offset") \
                                    .Attr<double>("dx"));

JAXFLIP_HAT_HANDLER(JaxflipHatSplatF32, ffi::F32, true)
JAXFLIP_HAT_HANDLER(JaxflipHatSplatF64, ffi::F64, true)
JAXFLIP_HAT_HANDLER(JaxflipHatGatherF32, ffi::F32, false)
JAXFLIP_HAT_HANDLER(JaxflipHatGatherF64, ffi::F64, false)
