// Hat-kernel (bi/trilinear) splat of per-point values onto lattices, and interpolation of
// lattice fields at points: XLA FFI custom calls for the CPU. They compute what
// jaxflip/grid.py's `hat_stencil` followed by `scatter` or `gather` computes, in one pass
// over the points (on two threads for large inputs), without the 2^d index and weight
// arrays that XLA materialises for its 2^d scatter-add and gather loops. One call serves one
// lattice, or the d face lattices of the MAC grid together (one division per axis, each
// lattice coordinate once per placement, one pass over x for all velocity components).
//
// Lattice coordinates follow grid.py, in the points' precision T:
//   s_k = clip((x_k - origin_k) / dx - offset_k, 0, n_k - 1),
//   b_k = min(floor(s_k), n_k - 2),  f_k = s_k - b_k,
// and corner c (bit k set: the upper node along k) has weight prod_k (c_k ? f_k : 1 - f_k).
// Each node or point sums its terms in the order the one-lattice call does, so the MAC call
// equals d one-lattice calls bit for bit. P2G's call takes its operator's own arrays: the
// splat of the live particles' velocities (`LiveVelocity`). The gather's derivative with
// respect to the points is the gradient call's (`gather_gradient_rows`); jaxflip/native
// gives every other derivative from the pure-JAX reference. `advance_call` is the end of a
// substep (G2P, the advection velocity, the walls, the dismissal) in one pass over the points,
// with the gathers' sums.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <type_traits>
#include <vector>

#include "two_threads.h"
#include "walls.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

struct Lattice {
  int64_t n[3];
  int64_t stride[3];
  int64_t nodes;
};

// Up to 3 lattices sampled at the same points: one (`splat`, `interpolate`) or the d face
// lattices of a MAC grid (`splat_faces`, `interpolate_faces`). Along each axis the lattices
// of one call take at most two placements (offset, node count): face lattice a is offset by
// 0 along axis a, with one node more, and by 1/2 along the others (grid.face_offset). A
// point's lattice coordinate along an axis is computed once per placement, not once per
// lattice, and the division t = (x - origin) / dx once per axis.
template <typename T>
struct Lattices {
  int count;
  int placements;        // 1 where every axis has one placement, else 2
  Lattice lat[3];
  int placement[3][3];   // [lattice][axis]: which of the axis' two placements
  T offset[3][2];        // [axis][placement], in cells
  int64_t n[3][2];       // [axis][placement]: nodes along the axis
  int64_t shift[3][8];   // [lattice][corner]: the corner's index relative to corner 0
};

// Stencils are computed for blocks of up to kBlock consecutive points, corner-major, in
// branch-free loops over the points that the compiler vectorises; the splat or gather then
// walks the block's corners. For the MAC gather at 3D 64^3 this measured about twice as
// fast as one point's stencil at a time (experiments/results/performance.md, row 24).
constexpr int kBlock = 64;
// Node indices along one axis are 32-bit (`BlockAxes`); 2^30 leaves room for a float32
// n - 1 that rounds up.
constexpr int64_t kMaxAxisNodes = int64_t{1} << 30;

template <typename T, int D>
struct Block {
  int64_t index[1 << D][kBlock];
  T weight[1 << D][kBlock];
};

// Per axis and placement, each point's lower node b = min(floor(s), n - 2) and fraction
// f = s - b of s = clip(t - offset, 0, n - 1), t = (x - origin) / dx. b is 32-bit: AVX2
// converts floats to 32-bit integers 8 at a time but has no conversion to 64-bit ones, and
// with int64 the loop that computes b and f stayed scalar: G2P and the advection's gather
// took ~1.4 times as long (performance.md, section 31). An axis has at most 2^30 nodes
// (`read_lattices` checks).
template <typename T, int D>
struct BlockAxes {
  int32_t lower[D][2][kBlock];
  T fraction[D][2][kBlock];
};

template <typename T, int D>
inline void block_axes(const T* __restrict x, int count, const T* origin, T dx,
                       const Lattices<T>& lats, BlockAxes<T, D>* __restrict a) {
  for (int k = 0; k < D; ++k) {
    T t[kBlock];
    for (int p = 0; p < count; ++p) t[p] = (x[p * D + k] - origin[k]) / dx;
    for (int v = 0; v < lats.placements; ++v) {
      const T offset = lats.offset[k][v];
      const T top = static_cast<T>(lats.n[k][v] - 1);
      const auto top_lower = static_cast<int32_t>(lats.n[k][v] - 2);
      for (int p = 0; p < count; ++p) {
        T s = t[p] - offset;
        // Written so that NaN lands on 0 (both comparisons false): every index stays in
        // bounds.
        s = s > T(0) ? s : T(0);
        s = s < top ? s : top;
        // s >= 0, so truncation is floor (std::floor is a libm call without SSE4.1).
        int32_t lower = static_cast<int32_t>(s);
        lower = lower < top_lower ? lower : top_lower;
        a->fraction[k][v][p] = s - static_cast<T>(lower);
        a->lower[k][v][p] = lower;
      }
    }
  }
}

// Lattice l's stencils for the block: corner c has bit D-1-k set for the upper node along
// axis k (itertools.product order: axis 0 slowest) and weight prod_k over the axes in order
// of (upper ? f : 1 - f), as grid.hat_stencil computes them.
template <typename T, int D>
inline void block_corners(const BlockAxes<T, D>& a, int count, const Lattices<T>& lats, int l,
                          Block<T, D>* __restrict st) {
  const int* placement = lats.placement[l];
  int64_t base[kBlock];
  for (int p = 0; p < count; ++p) base[p] = 0;
  for (int k = 0; k < D; ++k) {
    const int64_t stride = lats.lat[l].stride[k];
    const int32_t* lower = a.lower[k][placement[k]];
    for (int p = 0; p < count; ++p) base[p] += lower[p] * stride;
  }
  for (int c = 0; c < (1 << D); ++c) {
    const int64_t shift = lats.shift[l][c];
    for (int p = 0; p < count; ++p) st->index[c][p] = base[p] + shift;
    for (int p = 0; p < count; ++p) {
      T w = T(1);
      for (int k = 0; k < D; ++k) {
        const T f = a.fraction[k][placement[k]][p];
        const T factor = ((c >> (D - 1 - k)) & 1) ? f : T(1) - f;
        w = k == 0 ? factor : w * factor;
      }
      st->weight[c][p] = w;
    }
  }
}

using jaxflip::over_two_threads;

// What a point splats: `keep` marks the points of a block that contribute, `load` gives
// point p's C channels for lattice l.
//
// RowValues: values [N, count, C], lattice l taking values[p][l][0:C], every point.
template <typename T, int C>
struct RowValues {
  const T* values;
  int64_t row;  // count * C
  inline void keep(int64_t, int count, bool* keep) const {
    for (int p = 0; p < count; ++p) keep[p] = true;
  }
  inline void load(int64_t p, int l, T* v) const {
    const T* r = values + p * row + l * C;
    for (int j = 0; j < C; ++j) v[j] = r[j];
  }
};

// LiveVelocity: P2G's (momentum, weight) = (v[p][l], 1) of velocities v [N, count], from
// the live points whose position and velocity are finite only. A point that is not live
// adds nothing, whatever it holds: XLA's mass * v would spread a NaN or inf there (0 * NaN).
template <typename T, int D>
struct LiveVelocity {
  const T* x;
  const T* v;
  const bool* alive;
  int count;  // lattices = velocity components
  inline void keep(int64_t first, int points, bool* keep) const {
    for (int p = 0; p < points; ++p) {
      const int64_t q = first + p;
      bool finite = alive[q];
      for (int k = 0; k < D; ++k) finite = finite && std::isfinite(x[q * D + k]);
      for (int k = 0; k < count; ++k) finite = finite && std::isfinite(v[q * count + k]);
      keep[p] = finite;
    }
  }
  inline void load(int64_t p, int l, T* out) const {
    out[0] = v[p * count + l];
    out[1] = T(1);
  }
};

// Adds the points [begin, end) into `out[l]` ([nodes_l, C], already initialised), lattice l
// taking the channels `source` loads (above). C is a template argument so that a point's
// values stay in registers. Each node receives its points in point order, whatever the
// number of lattices. Widens [low[l], high[l]] to the nodes written, where given.
template <typename T, int D, int C, typename Source>
void splat_range(const T* __restrict x, const Source& source, int64_t begin, int64_t end,
                 const T* origin, T dx, const Lattices<T>& lats, T* const* out, int64_t* low,
                 int64_t* high) {
  Block<T, D> st;
  BlockAxes<T, D> axes;
  bool keep[kBlock];
  for (int64_t first = begin; first < end; first += kBlock) {
    const int count = static_cast<int>(end - first < kBlock ? end - first : kBlock);
    block_axes<T, D>(x + first * D, count, origin, dx, lats, &axes);
    source.keep(first, count, keep);
    for (int l = 0; l < lats.count; ++l) {
      block_corners<T, D>(axes, count, lats, l, &st);
      if (low != nullptr) {  // corner 0 is a point's lowest node, the last corner its highest
        for (int p = 0; p < count; ++p) {
          low[l] = st.index[0][p] < low[l] ? st.index[0][p] : low[l];
          const int64_t top = st.index[(1 << D) - 1][p];
          high[l] = top > high[l] ? top : high[l];
        }
      }
      T* __restrict target = out[l];
      for (int p = 0; p < count; ++p) {
        if (!keep[p]) continue;
        T v[C];
        source.load(first + p, l, v);
        // Corners 2m and 2m + 1 are neighbouring nodes along the last axis (stride 1), so
        // their 2C channels are contiguous: one vector read-modify-write per pair.
        for (int m = 0; m < (1 << (D - 1)); ++m) {
          T* node = target + st.index[2 * m][p] * C;
          const T lower = st.weight[2 * m][p], upper = st.weight[2 * m + 1][p];
          for (int j = 0; j < C; ++j) node[j] += lower * v[j];
          for (int j = 0; j < C; ++j) node[C + j] += upper * v[j];
        }
      }
    }
  }
}

// The second thread's buffer for lattice l, kept per calling thread between calls and all
// zero between them: a call takes back out what it added when it sums into the result. So
// a call allocates nothing after the first (fresh pages cost a fault each) and zeroes and
// sums only the nodes its second half of the points reached.
template <typename T>
std::vector<T>& second_buffer(int l) {
  thread_local std::vector<T> buffers[3];
  return buffers[l];
}

// Large inputs: the two halves of the points go to two threads and two sets of buffers,
// summed at the end (the scatter's read-modify-writes would race in one buffer). The first
// thread zeroes the result while the second splats its half, and both threads sum the
// second's buffer back in: at 3D 64^3 these two full passes over the three face lattices
// (6.4 MB) had run on one thread (performance.md, section 33).
template <typename T, int D, int C, typename Source>
void splat_rows(ffi::ThreadPool& pool, const T* x, const Source& source, int64_t points,
                const T* origin, T dx, const Lattices<T>& lats, T* const* out) {
  T* second[3];
  int64_t low[3], high[3];  // the nodes the second part writes
  const bool two_parts = jaxflip::splits(points);  // as over_two_threads decides
  auto zero_results = [&] {
    for (int l = 0; l < lats.count; ++l) {
      std::fill(out[l], out[l] + lats.lat[l].nodes * C, T(0));
    }
  };
  if (!two_parts) zero_results();
  for (int l = 0; l < lats.count; ++l) {
    const int64_t size = lats.lat[l].nodes * C;
    std::vector<T>& buffer = second_buffer<T>(l);
    if (two_parts && buffer.size() < static_cast<size_t>(size)) {
      buffer.assign(static_cast<size_t>(size), T(0));
    }
    second[l] = buffer.data();
    low[l] = lats.lat[l].nodes;
    high[l] = -1;
  }
  const bool split = over_two_threads(pool, points, [&](int64_t begin, int64_t end, int part) {
    if (part == 0) {
      if (two_parts) zero_results();
      splat_range<T, D, C>(x, source, begin, end, origin, dx, lats, out, nullptr, nullptr);
    } else {
      splat_range<T, D, C>(x, source, begin, end, origin, dx, lats, second, low, high);
    }
  });
  if (!split) return;
  // The written ranges of the lattices, end to end, split between the two threads.
  int64_t start[4] = {0, 0, 0, 0};
  for (int l = 0; l < lats.count; ++l) {
    const int64_t written = high[l] >= low[l] ? (high[l] + 1 - low[l]) * C : 0;
    start[l + 1] = start[l] + written;
  }
  over_two_threads(pool, start[lats.count], [&](int64_t begin, int64_t end, int) {
    for (int l = 0; l < lats.count; ++l) {
      const int64_t first = std::max(begin, start[l]), last = std::min(end, start[l + 1]);
      if (first >= last) continue;
      const int64_t node = low[l] * C + (first - start[l]);  // the first value's place
      T* __restrict target = out[l] + node;
      T* __restrict extra = second[l] + node;
      for (int64_t i = 0; i < last - first; ++i) {
        target[i] += extra[i];
        extra[i] = T(0);
      }
    }
  });
}

// Interpolation, the transpose of the splat: out[p][j][l] = sum_c w_pc field_l[node_pc][j],
// summed over the corners in grid.gather's order, for lattice l of `count` (out [N, C,
// count]). The per-point sums stay in registers (accumulating through `out`, which the
// compiler must assume may alias the fields, chains every corner through a store and a
// reload). Points are independent, so two threads take one half each.
template <typename T, int D, int C>
void gather_rows(ffi::ThreadPool& pool, const T* x, const T* const* fields, int64_t points,
                 const T* origin, T dx, const Lattices<T>& lats, T* out) {
  over_two_threads(pool, points, [&](int64_t begin, int64_t end, int) {
    Block<T, D> st;
    BlockAxes<T, D> axes;
    const int stride = lats.count;
    for (int64_t first = begin; first < end; first += kBlock) {
      const int count = static_cast<int>(end - first < kBlock ? end - first : kBlock);
      block_axes<T, D>(x + first * D, count, origin, dx, lats, &axes);
      for (int l = 0; l < lats.count; ++l) {
        block_corners<T, D>(axes, count, lats, l, &st);
        const T* __restrict field = fields[l];
        for (int p = 0; p < count; ++p) {
          T sum[C];
          for (int j = 0; j < C; ++j) sum[j] = T(0);
          for (int m = 0; m < (1 << (D - 1)); ++m) {  // corner pairs, as in the splat
            const T* node = field + st.index[2 * m][p] * C;
            const T lower = st.weight[2 * m][p], upper = st.weight[2 * m + 1][p];
            for (int j = 0; j < C; ++j) sum[j] += lower * node[j];
            for (int j = 0; j < C; ++j) sum[j] += upper * node[C + j];
          }
          T* __restrict o = out + (first + p) * C * stride;
          for (int j = 0; j < C; ++j) o[j * stride + l] = sum[j];
        }
      }
    }
  });
}

// The gradient of the interpolant with respect to the point, for the x-derivative of a
// gather (jaxflip/native's `_native_jvp`): out [N, D, C, count] holds, at [p][k][j][l],
// d/dx_k of sum_c w_c(x_p) fields[l][node_c][j] = sum_c s_ck prod_{i != k} factor_ci
// fields[l][node_c][j] / dx, with s_ck = +1 for the upper node along k and -1 for the lower.
// As in grid.weight_gradients, it is 0 along an axis where the point's lattice coordinate
// is not strictly inside (0, n - 1): there the clipped coordinate does not move with x.
template <typename T, int D, int C>
void gather_gradient_rows(ffi::ThreadPool& pool, const T* x, const T* const* fields,
                          int64_t points, const T* origin, T dx, const Lattices<T>& lats,
                          T* out) {
  over_two_threads(pool, points, [&](int64_t begin, int64_t end, int) {
    BlockAxes<T, D> axes;
    bool inside[D][2][kBlock];
    const int L = lats.count;
    for (int64_t first = begin; first < end; first += kBlock) {
      const int count = static_cast<int>(end - first < kBlock ? end - first : kBlock);
      block_axes<T, D>(x + first * D, count, origin, dx, lats, &axes);
      for (int k = 0; k < D; ++k) {
        for (int v = 0; v < lats.placements; ++v) {
          const T offset = lats.offset[k][v];
          const T top = static_cast<T>(lats.n[k][v] - 1);
          for (int p = 0; p < count; ++p) {
            const T coord = (x[(first + p) * D + k] - origin[k]) / dx - offset;
            inside[k][v][p] = coord > T(0) && coord < top;
          }
        }
      }
      for (int l = 0; l < L; ++l) {
        const int* placement = lats.placement[l];
        const T* __restrict field = fields[l];
        for (int p = 0; p < count; ++p) {
          int64_t base = 0;
          T f[D];
          for (int k = 0; k < D; ++k) {
            base += axes.lower[k][placement[k]][p] * lats.lat[l].stride[k];
            f[k] = axes.fraction[k][placement[k]][p];
          }
          T sum[D][C];
          for (int k = 0; k < D; ++k) {
            for (int j = 0; j < C; ++j) sum[k][j] = T(0);
          }
          for (int c = 0; c < (1 << D); ++c) {
            const T* node = field + (base + lats.shift[l][c]) * C;
            T factor[D];
            for (int k = 0; k < D; ++k) {
              factor[k] = ((c >> (D - 1 - k)) & 1) ? f[k] : T(1) - f[k];
            }
            for (int k = 0; k < D; ++k) {
              T g = ((c >> (D - 1 - k)) & 1) ? T(1) : T(-1);
              for (int i = 0; i < D; ++i) {
                if (i != k) g *= factor[i];
              }
              for (int j = 0; j < C; ++j) sum[k][j] += g * node[j];
            }
          }
          T* __restrict o = out + (first + p) * D * C * L;
          for (int k = 0; k < D; ++k) {
            const bool moves = inside[k][placement[k]][p];
            for (int j = 0; j < C; ++j) o[(k * C + j) * L + l] = moves ? sum[k][j] / dx : T(0);
          }
        }
      }
    }
  });
}

// Dispatch on the dimension and the channel count, which the loops take as template
// arguments: f(d, c) gets them as std::integral_constant tags.
template <int C>
using Channels = std::integral_constant<int, C>;

template <typename F>
ffi::Error with_sizes(int dim, int64_t channels, F&& f) {
  auto for_dim = [&](auto d) -> ffi::Error {
    switch (channels) {
      case 1: f(d, Channels<1>{}); break;
      case 2: f(d, Channels<2>{}); break;
      case 3: f(d, Channels<3>{}); break;
      case 4: f(d, Channels<4>{}); break;
      default: return ffi::Error::InvalidArgument("hat kernel: 1 to 4 channels");
    }
    return ffi::Error::Success();
  };
  return dim == 2 ? for_dim(std::integral_constant<int, 2>{})
                  : for_dim(std::integral_constant<int, 3>{});
}

// The lattices from the attributes: `shape` and `offset` hold `count` rows of d entries.
template <typename T>
ffi::Error read_lattices(int dim, int count, ffi::Span<const int64_t> shape,
                         ffi::Span<const double> offset, Lattices<T>* lats) {
  if (count < 1 || count > 3 || static_cast<int>(shape.size()) != count * dim ||
      static_cast<int>(offset.size()) != count * dim) {
    return ffi::Error::InvalidArgument("hat kernel: 1 to 3 lattices of d-entry attributes");
  }
  lats->count = count;
  for (int l = 0; l < count; ++l) {
    Lattice& lat = lats->lat[l];
    lat.nodes = 1;
    for (int k = dim - 1; k >= 0; --k) {
      const int64_t n = shape[l * dim + k];
      if (n < 2) return ffi::Error::InvalidArgument("hat kernel: >= 2 nodes per axis");
      if (n > kMaxAxisNodes) {
        return ffi::Error::InvalidArgument("hat kernel: at most 2^30 nodes per axis");
      }
      lat.n[k] = n;
      lat.stride[k] = lat.nodes;
      lat.nodes *= n;
    }
  }
  // Each axis' placements: the first lattice's, and at most one other.
  lats->placements = 1;
  for (int k = 0; k < dim; ++k) {
    int placements = 0;
    for (int l = 0; l < count; ++l) {
      const T o = static_cast<T>(offset[l * dim + k]);
      const int64_t n = lats->lat[l].n[k];
      int v = 0;
      while (v < placements && !(lats->offset[k][v] == o && lats->n[k][v] == n)) ++v;
      if (v == 2) {
        return ffi::Error::InvalidArgument(
            "hat kernel: lattices may take at most two placements along an axis");
      }
      if (v == placements) {
        lats->offset[k][v] = o;
        lats->n[k][v] = n;
        ++placements;
      }
      lats->placement[l][k] = v;
    }
    if (placements == 2) {
      lats->placements = 2;
    } else {  // where another axis has two, the second slot is computed too: repeat the first
      lats->offset[k][1] = lats->offset[k][0];
      lats->n[k][1] = lats->n[k][0];
    }
  }
  for (int l = 0; l < count; ++l) {
    for (int c = 0; c < (1 << dim); ++c) {
      int64_t shift = 0;
      for (int k = 0; k < dim; ++k) {
        shift += ((c >> (dim - 1 - k)) & 1) ? lats->lat[l].stride[k] : 0;
      }
      lats->shift[l][c] = shift;
    }
  }
  return ffi::Error::Success();
}

// What every handler reads first: the points x [N, d], d = 2 or 3, the grid origin (in T)
// and the `count` lattices (`read_lattices`).
template <typename T>
struct Geometry {
  int dim = 0;
  int64_t points = 0;
  T origin[3] = {};
  Lattices<T> lats;
};

template <typename T, typename Dims>
ffi::Error read_geometry(const Dims& x_dims, int count, ffi::Span<const int64_t> shape,
                         ffi::Span<const double> origin, ffi::Span<const double> offset,
                         Geometry<T>* g) {
  if (x_dims.size() != 2 || (x_dims[1] != 2 && x_dims[1] != 3) ||
      static_cast<int64_t>(origin.size()) != x_dims[1]) {
    return ffi::Error::InvalidArgument("hat kernel: x must be [N, d], d = 2 or 3, d origins");
  }
  g->dim = static_cast<int>(x_dims[1]);
  g->points = x_dims[0];
  for (int k = 0; k < g->dim; ++k) g->origin[k] = static_cast<T>(origin[k]);
  return read_lattices(g->dim, count, shape, offset, &g->lats);
}

// A splat's results, one [nodes_l, C] array per lattice, into out[l].
template <ffi::DataType DT>
ffi::Error read_results(ffi::RemainingRets& outs, const Lattices<ffi::NativeType<DT>>& lats,
                        int64_t channels, ffi::NativeType<DT>** out) {
  for (int l = 0; l < lats.count; ++l) {
    auto result = outs.get<ffi::Buffer<DT>>(l);
    if (!result.has_value()) return ffi::Error::InvalidArgument("hat kernel: result type");
    const auto o_dims = (*result)->dimensions();
    if (o_dims.size() != 2 || o_dims[0] != lats.lat[l].nodes || o_dims[1] != channels) {
      return ffi::Error::InvalidArgument("hat kernel: a result is not [nodes, C]");
    }
    out[l] = (*result)->typed_data();
  }
  return ffi::Error::Success();
}

// What a gather reads: the geometry (`read_geometry`) and its fields, one per lattice, each
// [nodes_l, C] with one C.
template <typename T>
struct GatherInputs {
  Geometry<T> g;
  const T* data[3] = {};
  int64_t channels = 0;
};

template <ffi::DataType DT>
ffi::Error read_gather(const ffi::Buffer<DT>& x, ffi::RemainingArgs& fields,
                       ffi::Span<const int64_t> shape, ffi::Span<const double> origin,
                       ffi::Span<const double> offset, GatherInputs<ffi::NativeType<DT>>* in) {
  const int count = static_cast<int>(fields.size());
  if (auto error = read_geometry(x.dimensions(), count, shape, origin, offset, &in->g);
      error.failure()) {
    return error;
  }
  for (int l = 0; l < count; ++l) {
    auto field = fields.get<ffi::Buffer<DT>>(l);
    if (!field.has_value()) return ffi::Error::InvalidArgument("hat kernel: field type");
    const auto f_dims = field->dimensions();
    if (f_dims.size() != 2 || f_dims[0] != in->g.lats.lat[l].nodes ||
        (l > 0 && f_dims[1] != in->channels)) {
      return ffi::Error::InvalidArgument("hat kernel: fields must be [nodes, C], one C");
    }
    in->channels = f_dims[1];
    in->data[l] = field->typed_data();
  }
  return ffi::Error::Success();
}

// Splat of values [N, C] onto one lattice ([nodes, C]), or, with `count` lattices
// (`RemainingRets`, one per lattice), of values [N, count, C] onto lattice l's [nodes_l, C].
template <ffi::DataType DT>
ffi::Error splat_call(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> values,
                      ffi::RemainingRets outs, ffi::Span<const int64_t> shape,
                      ffi::Span<const double> origin, ffi::Span<const double> offset,
                      double dx) {
  using T = ffi::NativeType<DT>;
  const int count = static_cast<int>(outs.size());
  Geometry<T> g;
  if (auto error = read_geometry(x.dimensions(), count, shape, origin, offset, &g);
      error.failure()) {
    return error;
  }
  const Lattices<T>& lats = g.lats;
  const int64_t points = g.points;
  const auto v_dims = values.dimensions();
  const bool one = count == 1 && v_dims.size() == 2;
  if (!one && !(v_dims.size() == 3 && v_dims[1] == count)) {
    return ffi::Error::InvalidArgument("hat kernel: values must be [N, C] or [N, lattices, C]");
  }
  const int64_t channels = v_dims[v_dims.size() - 1];
  if (v_dims[0] != points) return ffi::Error::InvalidArgument("hat kernel: values rows != N");
  T* out[3];
  if (auto error = read_results<DT>(outs, lats, channels, out); error.failure()) return error;
  return with_sizes(g.dim, channels, [&](auto d, auto c) {
    constexpr int C = decltype(c)::value;
    const RowValues<T, C> source{values.typed_data(), static_cast<int64_t>(count) * C};
    splat_rows<T, decltype(d)::value, C>(pool, x.typed_data(), source, points, g.origin,
                                         static_cast<T>(dx), lats, out);
  });
}

// Interpolation of one field [nodes, C] at the points ([N, C]), or of `count` fields
// (`RemainingArgs`, one per lattice, each [nodes_l, C]) into [N, C, count].
template <ffi::DataType DT>
ffi::Error gather_call(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::RemainingArgs fields,
                       ffi::Result<ffi::Buffer<DT>> out, ffi::Span<const int64_t> shape,
                       ffi::Span<const double> origin, ffi::Span<const double> offset,
                       double dx) {
  using T = ffi::NativeType<DT>;
  const int count = static_cast<int>(fields.size());
  GatherInputs<T> in;
  if (auto error = read_gather<DT>(x, fields, shape, origin, offset, &in); error.failure()) {
    return error;
  }
  const Geometry<T>& g = in.g;
  const Lattices<T>& lats = g.lats;
  const int64_t points = g.points;
  const int64_t channels = in.channels;
  const auto o_dims = out->dimensions();
  const bool shape_ok = ((o_dims.size() == 2 && count == 1) ||
                         (o_dims.size() == 3 && o_dims[2] == count)) &&
                        o_dims[0] == points && o_dims[1] == channels;
  if (!shape_ok) {
    return ffi::Error::InvalidArgument("hat kernel: result must be [N, C] or [N, C, lattices]");
  }
  return with_sizes(g.dim, channels, [&](auto d, auto c) {
    gather_rows<T, decltype(d)::value, decltype(c)::value>(pool, x.typed_data(), in.data, points,
                                                           g.origin, static_cast<T>(dx), lats,
                                                           out->typed_data());
  });
}

// The gradient of the interpolant of `count` fields (as `gather_call`'s) at the points:
// [N, d, C, count] (`gather_gradient_rows`).
template <ffi::DataType DT>
ffi::Error gather_gradient_call(ffi::ThreadPool pool, ffi::Buffer<DT> x,
                                ffi::RemainingArgs fields, ffi::Result<ffi::Buffer<DT>> out,
                                ffi::Span<const int64_t> shape, ffi::Span<const double> origin,
                                ffi::Span<const double> offset, double dx) {
  using T = ffi::NativeType<DT>;
  GatherInputs<T> in;
  if (auto error = read_gather<DT>(x, fields, shape, origin, offset, &in); error.failure()) {
    return error;
  }
  const Geometry<T>& g = in.g;
  const auto o_dims = out->dimensions();
  if (o_dims.size() != 4 || o_dims[0] != g.points || o_dims[1] != g.dim ||
      o_dims[2] != in.channels || o_dims[3] != g.lats.count) {
    return ffi::Error::InvalidArgument("hat kernel: gradient must be [N, d, C, lattices]");
  }
  return with_sizes(g.dim, in.channels, [&](auto d, auto c) {
    gather_gradient_rows<T, decltype(d)::value, decltype(c)::value>(
        pool, x.typed_data(), in.data, g.points, g.origin, static_cast<T>(dx), g.lats,
        out->typed_data());
  });
}

// P2G's splat of the live points' velocities v [N, count] onto `count` lattices (the d
// face lattices): lattice l gets (sum_p w v[p][l], sum_p w) as [nodes_l, 2] (`LiveVelocity`).
template <ffi::DataType DT>
ffi::Error splat_velocity_call(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> v,
                               ffi::Buffer<ffi::PRED> alive, ffi::RemainingRets outs,
                               ffi::Span<const int64_t> shape, ffi::Span<const double> origin,
                               ffi::Span<const double> offset, double dx) {
  using T = ffi::NativeType<DT>;
  const int count = static_cast<int>(outs.size());
  Geometry<T> g;
  if (auto error = read_geometry(x.dimensions(), count, shape, origin, offset, &g);
      error.failure()) {
    return error;
  }
  const Lattices<T>& lats = g.lats;
  const int64_t points = g.points;
  const auto v_dims = v.dimensions();
  if (v_dims.size() != 2 || v_dims[0] != points || v_dims[1] != count) {
    return ffi::Error::InvalidArgument("hat kernel: v must be [N, lattices]");
  }
  if (alive.dimensions().size() != 1 || alive.dimensions()[0] != points) {
    return ffi::Error::InvalidArgument("hat kernel: alive must be [N]");
  }
  T* out[3];
  if (auto error = read_results<DT>(outs, lats, 2, out); error.failure()) return error;
  return with_sizes(g.dim, 2, [&](auto d, auto) {  // (momentum, weight): 2 channels
    constexpr int D = decltype(d)::value;
    const LiveVelocity<T, D> source{x.typed_data(), v.typed_data(), alive.typed_data(), count};
    splat_rows<T, D, 2>(pool, x.typed_data(), source, points, g.origin, static_cast<T>(dx), lats,
                        out);
  });
}

// ---------------------------------------------------------------------------------------
// The particles' update from the projected grid, the end of a substep without colliders
// (jaxflip/advance.py), in one pass over the particles where the step made three kernel
// calls and XLA's passes between them. Per particle, the operations of the composition:
//   (pic, change) = the stacked fields (u_new, u_new - u_old) at x        (G2P's gather)
//   v' = live ? flip (v + change) + (1 - flip) pic : v                      (the FLIP blend)
//   u_move = rk2: u_new at x + (dt / 2) pic; euler: pic; particle: v'       (advect.velocity)
//   (x_out, v_out) = move_one(x, u_move, v')                                (walls.h)
//   alive_out = live, inside the domain, |v_out|^2 < kill^2, x, x_out, v_out finite
//   (dismiss.dismiss), and the largest |x_out - x|^2 over the live particles (the CFL),
//   leaving out a NaN one (XLA's max over an array with NaN depends on the order).
// The gathers sum their corners in gather_rows' order, so pic, change and the RK2 sample are
// its sums bit for bit; the blend and the midpoint round as XLA:CPU rounds those lines (a
// multiply-add where it contracts one, `mul_add`).
using jaxflip::mul_add;
using jaxflip::Response;

enum Advection : int64_t { kRK2 = 0, kEuler = 1, kParticle = 2 };

template <typename T>
struct AdvanceInputs {
  T flip, dt, damping, friction;
  T low[3], high[3];                 // the walls' box (collide.wall_bounds)
  T domain_low[3], domain_high[3];   // the domain, outside which a particle is dismissed
  T kill2;                           // kill_speed^2
};

template <typename T>
inline bool finite(T a) {
  return std::abs(a) <= std::numeric_limits<T>::max();  // false for NaN and +-inf
}

// The points [begin, end); returns the largest |x_out - x|^2 of the live ones whose move is
// not NaN (0 if none).
template <typename T, int D, Response R, Advection A>
T advance_range(const T* __restrict x, const T* __restrict v, const bool* __restrict alive,
                const T* const* fields, int64_t begin, int64_t end, const T* origin, T dx,
                const Lattices<T>& lats, const AdvanceInputs<T>& in, T* __restrict x_out,
                T* __restrict v_out, bool* __restrict alive_out) {
  Block<T, D> st;
  BlockAxes<T, D> axes;
  T pic[kBlock][D], change[kBlock][D], midpoint[kBlock][D], move[kBlock][D];
  const T keep = T(1) - in.flip;
  const T half_dt = T(0.5) * in.dt;
  T domain_low[kBlock * D], domain_high[kBlock * D];  // the box, repeated for a block
  for (int i = 0; i < kBlock * D; ++i) {
    domain_low[i] = in.domain_low[i % D];
    domain_high[i] = in.domain_high[i % D];
  }
  T largest = T(0);
  for (int64_t first = begin; first < end; first += kBlock) {
    const int count = static_cast<int>(end - first < kBlock ? end - first : kBlock);
    block_axes<T, D>(x + first * D, count, origin, dx, lats, &axes);
    for (int l = 0; l < D; ++l) {
      block_corners<T, D>(axes, count, lats, l, &st);
      const T* __restrict field = fields[l];
      for (int p = 0; p < count; ++p) {
        T sum[2] = {T(0), T(0)};
        for (int m = 0; m < (1 << (D - 1)); ++m) {
          const T* node = field + st.index[2 * m][p] * 2;
          const T lower = st.weight[2 * m][p], upper = st.weight[2 * m + 1][p];
          for (int j = 0; j < 2; ++j) sum[j] += lower * node[j];
          for (int j = 0; j < 2; ++j) sum[j] += upper * node[2 + j];
        }
        pic[p][l] = sum[0];
        change[p][l] = sum[1];
      }
    }
    for (int p = 0; p < count; ++p) {
      const bool live = alive[first + p];
      for (int k = 0; k < D; ++k) {
        const T vp = v[(first + p) * D + k];
        const T blended = mul_add(in.flip, vp + change[p][k], keep * pic[p][k]);
        change[p][k] = live ? blended : vp;  // from here on: the particle's new velocity
        midpoint[p][k] = mul_add(half_dt, pic[p][k], x[(first + p) * D + k]);
      }
    }
    if (A == kRK2) {
      block_axes<T, D>(&midpoint[0][0], count, origin, dx, lats, &axes);
      for (int l = 0; l < D; ++l) {
        block_corners<T, D>(axes, count, lats, l, &st);
        const T* __restrict field = fields[l];
        for (int p = 0; p < count; ++p) {
          T sum = T(0);
          for (int m = 0; m < (1 << (D - 1)); ++m) {
            const T* node = field + st.index[2 * m][p] * 2;
            sum += st.weight[2 * m][p] * node[0];
            sum += st.weight[2 * m + 1][p] * node[2];
          }
          move[p][l] = sum;
        }
      }
    }
    for (int p = 0; p < count; ++p) {
      const int64_t q = first + p;
      const T* u = A == kRK2 ? move[p] : A == kEuler ? pic[p] : change[p];
      jaxflip::move_one<T, D, R>(x + q * D, u, change[p], alive[q], in.dt, in.damping,
                                 in.friction, in.low, in.high, x_out + q * D, v_out + q * D);
    }
    // The dismissal and the displacement: first each coordinate's tests, in one flat loop
    // over the block's count * D values (it vectorises), then each particle's.
    const int64_t values = static_cast<int64_t>(count) * D;
    const T* xo = x_out + first * D;
    const T* vo = v_out + first * D;
    const T* xs = x + first * D;
    bool ok[kBlock * D];
    for (int64_t i = 0; i < values; ++i) {
      ok[i] = (xo[i] >= domain_low[i]) & (xo[i] <= domain_high[i]) & finite(xo[i]) &
              finite(vo[i]) & finite(xs[i]);
    }
    T moved[kBlock];
    for (int p = 0; p < count; ++p) {
      bool kept = alive[first + p];
      T speed2 = T(0), moved2 = T(0);
      for (int k = 0; k < D; ++k) {
        const int64_t i = p * D + k;
        kept = kept & ok[i];
        speed2 = k == 0 ? vo[i] * vo[i] : mul_add(vo[i], vo[i], speed2);
        const T step = xo[i] - xs[i];
        moved2 = k == 0 ? step * step : mul_add(step, step, moved2);
      }
      alive_out[first + p] = kept & (speed2 < in.kill2);
      // A NaN move is left out: that particle is dismissed (its x_out is not finite).
      moved[p] = alive[first + p] && moved2 == moved2 ? moved2 : T(0);
    }
    for (int p = 0; p < count; ++p) largest = moved[p] > largest ? moved[p] : largest;
  }
  return largest;
}

template <typename T, int D, Response R, Advection A>
T advance_all(ffi::ThreadPool& pool, const T* x, const T* v, const bool* alive,
              const T* const* fields, int64_t points, const T* origin, T dx,
              const Lattices<T>& lats, const AdvanceInputs<T>& in, T* x_out, T* v_out,
              bool* alive_out) {
  T largest[2] = {T(0), T(0)};
  jaxflip::over_two_threads(pool, points, [&](int64_t begin, int64_t end, int part) {
    largest[part] = advance_range<T, D, R, A>(x, v, alive, fields, begin, end, origin, dx, lats,
                                              in, x_out, v_out, alive_out);
  });
  return largest[1] > largest[0] ? largest[1] : largest[0];
}

// x, v [N, d], alive [N], the scalars flip, dt, damping, friction, and the d stacked face
// fields [M_a, 2] of (u_new, u_new - u_old); results x_out, v_out [N, d], alive_out [N] and
// the largest squared displacement [] (`advance_range`).
template <ffi::DataType DT>
ffi::Error advance_call(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> v,
                        ffi::Buffer<ffi::PRED> alive, ffi::Buffer<DT> flip, ffi::Buffer<DT> dt,
                        ffi::Buffer<DT> damping, ffi::Buffer<DT> friction,
                        ffi::RemainingArgs fields, ffi::Result<ffi::Buffer<DT>> x_out,
                        ffi::Result<ffi::Buffer<DT>> v_out,
                        ffi::Result<ffi::Buffer<ffi::PRED>> alive_out,
                        ffi::Result<ffi::Buffer<DT>> moved2, ffi::Span<const int64_t> shape,
                        ffi::Span<const double> origin, ffi::Span<const double> offset,
                        double dx, ffi::Span<const double> low, ffi::Span<const double> high,
                        ffi::Span<const double> domain_low, ffi::Span<const double> domain_high,
                        double kill2, int64_t response, int64_t advection) {
  using T = ffi::NativeType<DT>;
  GatherInputs<T> g_in;
  if (auto error = read_gather<DT>(x, fields, shape, origin, offset, &g_in); error.failure()) {
    return error;
  }
  const Geometry<T>& g = g_in.g;
  const int dim = g.dim;
  const int64_t points = g.points;
  if (g.lats.count != dim || g_in.channels != 2) {
    return ffi::Error::InvalidArgument("advance kernel: d face fields [M_a, 2]");
  }
  const auto v_dims = v.dimensions();
  if (v_dims.size() != 2 || v_dims[0] != points || v_dims[1] != dim ||
      alive.dimensions().size() != 1 || alive.dimensions()[0] != points) {
    return ffi::Error::InvalidArgument("advance kernel: v must be [N, d] and alive [N]");
  }
  if (flip.element_count() != 1 || dt.element_count() != 1 || damping.element_count() != 1 ||
      friction.element_count() != 1 || moved2->element_count() != 1) {
    return ffi::Error::InvalidArgument("advance kernel: flip, dt, damping, friction are scalars");
  }
  for (const auto* bound : {&low, &high, &domain_low, &domain_high}) {
    if (static_cast<int>(bound->size()) != dim) {
      return ffi::Error::InvalidArgument("advance kernel: the boxes need d entries");
    }
  }
  if ((response != jaxflip::kReflect && response != jaxflip::kThesis) || advection < kRK2 ||
      advection > kParticle) {
    return ffi::Error::InvalidArgument("advance kernel: unknown response or advection");
  }
  AdvanceInputs<T> in;
  in.flip = flip.typed_data()[0];
  in.dt = dt.typed_data()[0];
  in.damping = damping.typed_data()[0];
  in.friction = friction.typed_data()[0];
  for (int k = 0; k < dim; ++k) {
    in.low[k] = static_cast<T>(low[k]);
    in.high[k] = static_cast<T>(high[k]);
    in.domain_low[k] = static_cast<T>(domain_low[k]);
    in.domain_high[k] = static_cast<T>(domain_high[k]);
  }
  in.kill2 = static_cast<T>(kill2);
  T* largest = moved2->typed_data();
  auto run = [&](auto d, auto r, auto a) {
    *largest = advance_all<T, decltype(d)::value, decltype(r)::value, decltype(a)::value>(
        pool, x.typed_data(), v.typed_data(), alive.typed_data(), g_in.data, points, g.origin,
        static_cast<T>(dx), g.lats, in, x_out->typed_data(), v_out->typed_data(),
        alive_out->typed_data());
  };
  auto for_response = [&](auto d, auto a) {
    if (response == jaxflip::kReflect) {
      run(d, std::integral_constant<Response, jaxflip::kReflect>{}, a);
    } else {
      run(d, std::integral_constant<Response, jaxflip::kThesis>{}, a);
    }
  };
  auto for_dim = [&](auto d) {
    switch (advection) {
      case kRK2: for_response(d, std::integral_constant<Advection, kRK2>{}); break;
      case kEuler: for_response(d, std::integral_constant<Advection, kEuler>{}); break;
      default: for_response(d, std::integral_constant<Advection, kParticle>{}); break;
    }
  };
  if (dim == 2) {
    for_dim(std::integral_constant<int, 2>{});
  } else {
    for_dim(std::integral_constant<int, 3>{});
  }
  return ffi::Error::Success();
}

}  // namespace

// One handler per operation and precision. The lattice attributes hold one row of d entries
// per lattice: one row for `splat`/`interpolate`, d rows for the MAC faces.
#define JAXFLIP_HAT_ATTRS                          \
  .Attr<ffi::Span<const int64_t>>("shape")         \
      .Attr<ffi::Span<const double>>("origin")     \
      .Attr<ffi::Span<const double>>("offset")     \
      .Attr<double>("dx")

#define JAXFLIP_HAT_SPLAT(name, DT)                                                   \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(name, splat_call<DT>,                                 \
                                ffi::Ffi::Bind()                                      \
                                    .Ctx<ffi::ThreadPool>()                           \
                                    .Arg<ffi::Buffer<DT>>()                           \
                                    .Arg<ffi::Buffer<DT>>()                           \
                                    .RemainingRets() JAXFLIP_HAT_ATTRS);
// The gather and the gradient of the interpolant take the same operands: x and the fields.
#define JAXFLIP_HAT_GATHER(name, call, DT)                                            \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(name, call<DT>,                                       \
                                ffi::Ffi::Bind()                                      \
                                    .Ctx<ffi::ThreadPool>()                           \
                                    .Arg<ffi::Buffer<DT>>()                           \
                                    .RemainingArgs()                                  \
                                    .Ret<ffi::Buffer<DT>>() JAXFLIP_HAT_ATTRS);

JAXFLIP_HAT_SPLAT(JaxflipHatSplatF32, ffi::F32)
JAXFLIP_HAT_SPLAT(JaxflipHatSplatF64, ffi::F64)
JAXFLIP_HAT_GATHER(JaxflipHatGatherF32, gather_call, ffi::F32)
JAXFLIP_HAT_GATHER(JaxflipHatGatherF64, gather_call, ffi::F64)
JAXFLIP_HAT_GATHER(JaxflipHatGatherGradientF32, gather_gradient_call, ffi::F32)
JAXFLIP_HAT_GATHER(JaxflipHatGatherGradientF64, gather_gradient_call, ffi::F64)

#define JAXFLIP_HAT_SPLAT_VELOCITY(name, DT)                                          \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(name, splat_velocity_call<DT>,                        \
                                ffi::Ffi::Bind()                                      \
                                    .Ctx<ffi::ThreadPool>()                           \
                                    .Arg<ffi::Buffer<DT>>()                           \
                                    .Arg<ffi::Buffer<DT>>()                           \
                                    .Arg<ffi::Buffer<ffi::PRED>>()                    \
                                    .RemainingRets() JAXFLIP_HAT_ATTRS);
JAXFLIP_HAT_SPLAT_VELOCITY(JaxflipHatSplatVelocityF32, ffi::F32)
JAXFLIP_HAT_SPLAT_VELOCITY(JaxflipHatSplatVelocityF64, ffi::F64)

#define JAXFLIP_HAT_ADVANCE(name, DT)                                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(name, advance_call<DT>,                               \
                                ffi::Ffi::Bind()                                      \
                                    .Ctx<ffi::ThreadPool>()                           \
                                    .Arg<ffi::Buffer<DT>>()                           \
                                    .Arg<ffi::Buffer<DT>>()                           \
                                    .Arg<ffi::Buffer<ffi::PRED>>()                    \
                                    .Arg<ffi::Buffer<DT>>()                           \
                                    .Arg<ffi::Buffer<DT>>()                           \
                                    .Arg<ffi::Buffer<DT>>()                           \
                                    .Arg<ffi::Buffer<DT>>()                           \
                                    .RemainingArgs()                                  \
                                    .Ret<ffi::Buffer<DT>>()                           \
                                    .Ret<ffi::Buffer<DT>>()                           \
                                    .Ret<ffi::Buffer<ffi::PRED>>()                    \
                                    .Ret<ffi::Buffer<DT>>() JAXFLIP_HAT_ATTRS         \
                                    .Attr<ffi::Span<const double>>("low")             \
                                    .Attr<ffi::Span<const double>>("high")            \
                                    .Attr<ffi::Span<const double>>("domain_low")      \
                                    .Attr<ffi::Span<const double>>("domain_high")     \
                                    .Attr<double>("kill2")                            \
                                    .Attr<int64_t>("response")                        \
                                    .Attr<int64_t>("advection"));
JAXFLIP_HAT_ADVANCE(JaxflipAdvanceParticlesF32, ffi::F32)
JAXFLIP_HAT_ADVANCE(JaxflipAdvanceParticlesF64, ffi::F64)
