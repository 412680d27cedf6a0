// Three XLA FFI custom calls for the CPU that make one pass over the particles: the fluid
// mark (`mark_call`, surface.mark_fluid; see its comment), the body-force accelerations
// (`accelerate_call`, forces.accelerations; see its comment), and the particles' move through
// the advection velocity with their collision with the domain walls: jaxflip/collide.py's
// `advance_and_collide_walls` (x <- x + dt u on live particles, then `collide_walls`) in one
// pass over the particles. XLA:CPU ran that as four to six loops over the [N, d] arrays,
// each re-reading them, and their reductions over the short axis d did not vectorise:
// ~3 ms at 201k particles in 3D (experiments/results/performance.md, section 20).
//
// Per particle, the operations of the XLA expression:
//   x' = alive ? x + dt u : x
//   below_k = x'_k < low_k, above_k = x'_k > high_k; hit = alive and some below_k or above_k
//   n_k = below_k - above_k, normalised (n = 0 when no wall is touched)
//   v_out = hit ? response(v, n) : v,   x_out = hit ? min(max(x', low), high) : x'
// with the wall response "reflect" or "thesis" of collide.collision_response. A NaN stays
// a NaN (no comparison holds for it; min and max keep it, as jnp.clip does). XLA:CPU
// contracts a * b + c into one multiply-add on a CPU with FMA instructions; so does
// walls.h's `mul_add` (the library is otherwise built with -ffp-contract=off), which makes
// the positions XLA's bit for bit. The velocities of particles that touch a wall agree to float
// rounding: XLA normalises the normal with the CPU's approximate reciprocal square root and
// two Newton steps, this kernel with a square root and a division. Only values are computed
// here; jaxflip/native gives the call the derivative of the pure-JAX reference.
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

using jaxflip::kReflect;
using jaxflip::kThesis;
using jaxflip::Response;

// Most particles touch no wall: they keep v, and clipping leaves their x' as it is (a NaN
// included), so only the few that touch one take the branch with the normal's square root.
template <typename T, int D, Response R>
void move_range(const T* __restrict x, const T* __restrict u, const T* __restrict v,
                const bool* __restrict alive, int64_t begin, int64_t end, T dt, T damping,
                T friction, const T* low, const T* high, T* __restrict x_out,
                T* __restrict v_out) {
  for (int64_t p = begin; p < end; ++p) {
    jaxflip::move_one<T, D, R>(x + p * D, u + p * D, v + p * D, alive[p], dt, damping,
                               friction, low, high, x_out + p * D, v_out + p * D);
  }
}

template <typename T, int D, Response R>
void move_all(ffi::ThreadPool& pool, const T* x, const T* u, const T* v, const bool* alive,
              int64_t points, T dt, T damping, T friction, const T* low, const T* high,
              T* x_out, T* v_out) {
  jaxflip::over_two_threads(pool, points, [&](int64_t begin, int64_t end, int) {
    move_range<T, D, R>(x, u, v, alive, begin, end, dt, damping, friction, low, high, x_out,
                        v_out);
  });
}

template <ffi::DataType DT>
ffi::Error move_call(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> u, ffi::Buffer<DT> v,
                     ffi::Buffer<ffi::PRED> alive, ffi::Buffer<DT> dt, ffi::Buffer<DT> damping,
                     ffi::Buffer<DT> friction, ffi::Result<ffi::Buffer<DT>> x_out,
                     ffi::Result<ffi::Buffer<DT>> v_out, ffi::Span<const double> low,
                     ffi::Span<const double> high, int64_t response) {
  using T = ffi::NativeType<DT>;
  const auto dims = x.dimensions();
  if (dims.size() != 2 || (dims[1] != 2 && dims[1] != 3)) {
    return ffi::Error::InvalidArgument("particle kernel: x must be [N, 2] or [N, 3]");
  }
  const int64_t points = dims[0];
  const int dim = static_cast<int>(dims[1]);
  for (const auto* other : {&u, &v}) {
    const auto o = other->dimensions();
    if (o.size() != 2 || o[0] != points || o[1] != dim) {
      return ffi::Error::InvalidArgument("particle kernel: u and v must be shaped like x");
    }
  }
  if (alive.dimensions().size() != 1 || alive.dimensions()[0] != points) {
    return ffi::Error::InvalidArgument("particle kernel: alive must be [N]");
  }
  if (dt.element_count() != 1 || damping.element_count() != 1 ||
      friction.element_count() != 1) {
    return ffi::Error::InvalidArgument("particle kernel: dt, damping, friction are scalars");
  }
  if (static_cast<int>(low.size()) != dim || static_cast<int>(high.size()) != dim) {
    return ffi::Error::InvalidArgument("particle kernel: low and high need d entries");
  }
  if (response != kReflect && response != kThesis) {
    return ffi::Error::InvalidArgument("particle kernel: response is 0 (reflect) or 1 (thesis)");
  }
  T lo[3], hi[3];
  for (int k = 0; k < dim; ++k) {
    lo[k] = static_cast<T>(low[k]);
    hi[k] = static_cast<T>(high[k]);
  }
  const T step = dt.typed_data()[0];
  const T damp = damping.typed_data()[0];
  const T fric = friction.typed_data()[0];
  auto run = [&](auto d, auto r) {
    move_all<T, decltype(d)::value, decltype(r)::value>(
        pool, x.typed_data(), u.typed_data(), v.typed_data(), alive.typed_data(), points, step,
        damp, fric, lo, hi, x_out->typed_data(), v_out->typed_data());
  };
  auto for_dim = [&](auto d) {
    if (response == kReflect) {
      run(d, std::integral_constant<Response, kReflect>{});
    } else {
      run(d, std::integral_constant<Response, kThesis>{});
    }
  };
  if (dim == 2) {
    for_dim(std::integral_constant<int, 2>{});
  } else {
    for_dim(std::integral_constant<int, 3>{});
  }
  return ffi::Error::Success();
}

// The fluid cells, `surface.mark_fluid`: a cell is fluid where a live particle with a
// finite position lies in it and it is not solid. A particle's cell is the XLA
// expression's, clip(floor((x - origin) / dx), 0, shape - 1) per axis, computed as XLA
// computes it: its simplifier turns the division by the constant dx into a product with
// 1 / dx, rounded in the array's type; the clamp comes before the conversion to an integer,
// where XLA's saturating conversion and clip put it too. So the cells are XLA's exactly.
// Blocks of kMarkBlock particles: their cells first, in a loop of selects (it vectorises),
// then the marks, one store per particle; -1 for a particle that is not counted.
constexpr int64_t kMarkBlock = 256;

template <typename T, int D>
void mark_all(const T* x, const bool* alive, const bool* solid, int64_t points,
              const T* origin, T dx, const int64_t* shape, int64_t cells, bool* fluid) {
  std::fill(fluid, fluid + cells, false);
  const T inverse_dx = T(1) / dx;
  int32_t stride[D];
  T top[D];
  stride[D - 1] = 1;
  for (int k = D - 2; k >= 0; --k) stride[k] = stride[k + 1] * static_cast<int32_t>(shape[k + 1]);
  for (int k = 0; k < D; ++k) top[k] = T(shape[k] - 1);
  int32_t cell[kMarkBlock];
  for (int64_t begin = 0; begin < points; begin += kMarkBlock) {
    const int64_t count = std::min(kMarkBlock, points - begin);
    const T* xb = x + begin * D;
    const bool* ab = alive + begin;
    for (int64_t p = 0; p < count; ++p) cell[p] = ab[p];  // 32-bit lanes below
    for (int64_t p = 0; p < count; ++p) {
      bool counted = cell[p] != 0;
      int32_t index = 0;
      for (int k = 0; k < D; ++k) {
        const T position = xb[p * D + k];
        // |x| <= max is false for NaN and +-inf: the finite test, as a select.
        counted = counted & (std::abs(position) <= std::numeric_limits<T>::max());
        T i = std::floor((position - origin[k]) * inverse_dx);
        i = i < T(0) ? T(0) : i;
        i = i > top[k] ? top[k] : i;
        i = counted ? i : T(0);
        index += static_cast<int32_t>(i) * stride[k];  // int32, as XLA's cell index
      }
      cell[p] = counted ? index : -1;
    }
    for (int64_t p = 0; p < count; ++p) {
      if (cell[p] >= 0) fluid[cell[p]] = true;
    }
  }
  // As bytes (a bool is 0 or 1), so that the loop vectorises.
  auto* marks = reinterpret_cast<uint8_t*>(fluid);
  const auto* walls = reinterpret_cast<const uint8_t*>(solid);
  for (int64_t c = 0; c < cells; ++c) marks[c] = marks[c] & (walls[c] ^ 1);
}

template <ffi::DataType DT>
ffi::Error mark_call(ffi::Buffer<DT> x, ffi::Buffer<ffi::PRED> alive,
                     ffi::Buffer<ffi::PRED> solid, ffi::Result<ffi::Buffer<ffi::PRED>> fluid,
                     ffi::Span<const double> origin, double dx) {
  using T = ffi::NativeType<DT>;
  const auto xd = x.dimensions();
  const auto cells = solid.dimensions();
  const int dim = static_cast<int>(cells.size());
  if (xd.size() != 2 || (dim != 2 && dim != 3) || xd[1] != dim) {
    return ffi::Error::InvalidArgument("mark kernel: x is [N, d] and solid d-dimensional, d 2 or 3");
  }
  if (alive.element_count() != static_cast<size_t>(xd[0]) ||
      fluid->element_count() != solid.element_count() ||
      static_cast<int>(origin.size()) != dim) {
    return ffi::Error::InvalidArgument("mark kernel: alive [N], fluid shaped like solid, d origins");
  }
  T lo[3];
  int64_t shape[3];
  for (int k = 0; k < dim; ++k) {
    lo[k] = static_cast<T>(origin[k]);
    shape[k] = cells[k];
  }
  const auto run = [&](auto d) {
    mark_all<T, decltype(d)::value>(x.typed_data(), alive.typed_data(), solid.typed_data(),
                                    xd[0], lo, static_cast<T>(dx), shape,
                                    static_cast<int64_t>(solid.element_count()),
                                    fluid->typed_data());
  };
  if (dim == 2) {
    run(std::integral_constant<int, 2>{});
  } else {
    run(std::integral_constant<int, 3>{});
  }
  return ffi::Error::Success();
}

// The body-force accelerations, `forces.accelerations`: a_p = gravity + sum_g w_pg a_g, the
// soft group weights w_pg = softmax_g(-sharpness |c_p - c_g|^2) of the particle's colour
// c_p, in the XLA expression's order of operations (its two-group form with one
// exponential where there are two groups). XLA:CPU ran this elementwise work as fusions
// that its cost model splits between the two threads, and at 16k-25k particles the
// hand-over cost more than the arithmetic: ~0.4 ms of a 3.9 ms step at 2D 128^2
// (experiments/results/performance.md, section 33). The exponential differs: XLA's own
// approximation there, `exp_of` here, so the two agree to float rounding, not bit for bit.

// e^x in float: x = n ln 2 + r with n = round(x / ln 2), |r| <= ln 2 / 2, and e^r by its
// Taylor series to r^7 (the remainder is below 6e-9 of the result, under half a float ulp),
// times 2^n put into the exponent bits. Without branches, so that a loop of it vectorises
// (std::exp is a call per element). The kernel's arguments are <= 0 (-|gap|, a logit less
// the largest). Below -87.33 (e^x under float's smallest normal) it gives 0 where XLA gives
// a subnormal, above 88.37 infinity (float overflows at 88.72), and NaN for NaN.
inline float exp_of(float x) {
  const float lowest = -87.33654f, highest = 88.72283f;
  float clamped = x > lowest ? x : lowest;
  clamped = clamped < highest ? clamped : highest;
  const float t = clamped * 1.44269504f;  // 1 / ln 2
  const auto n = static_cast<int32_t>(t < 0.0f ? t - 0.5f : t + 0.5f);
  const float nf = static_cast<float>(n);
  // ln 2 in two parts, the first exact in 9 bits, so that n * ln2_high is exact.
  const float r = (clamped - nf * 0.693359375f) - nf * -2.12194440e-4f;
  float series = 1.0f / 5040.0f;
  series = series * r + 1.0f / 720.0f;
  series = series * r + 1.0f / 120.0f;
  series = series * r + 1.0f / 24.0f;
  series = series * r + 1.0f / 6.0f;
  series = series * r + 0.5f;
  series = series * r + 1.0f;
  series = series * r + 1.0f;
  // 2^n: n is in [-126, 128] after the clamp. A bit cast, not std::memcpy: with the copy
  // GCC 12 did not vectorise the loops that call this.
  const float scale = __builtin_bit_cast(float, (n + 127) << 23);
  const float value = x < lowest ? 0.0f : series * scale;
  return x != x ? x : value;
}

inline double exp_of(double x) { return std::exp(x); }

constexpr int kForceBlock = 256;
constexpr int kMaxColourChannels = 4;

// All points: their colours (K channels) against the G group colours, the weights, then
// the accelerations (D components), block by block with the particles innermost so that
// each loop vectorises. `logits` holds G * kForceBlock scratch values. One thread: on two,
// the kernel lost to XLA above 64k particles and is not called there (native/__init__.py).
template <typename T, int D>
void accelerate_all(const T* __restrict colour, int64_t points, int channels, int groups,
                    const T* group_colour, const T* group_accel, const T* gravity,
                    T sharpness, T* __restrict logits, T* __restrict out) {
  for (int64_t first = 0; first < points; first += kForceBlock) {
    const int count = static_cast<int>(std::min<int64_t>(kForceBlock, points - first));
    // The block's colours channel by channel, once, so that each group's loop reads them
    // contiguously rather than at the stride of [N, K].
    const T* c = colour + first * channels;
    T planar[kMaxColourChannels][kForceBlock];
    if (channels == 3) {  // RGB: a fixed stride, so that the copy vectorises
      for (int p = 0; p < count; ++p) {
        for (int j = 0; j < 3; ++j) planar[j][p] = c[p * 3 + j];
      }
    } else {
      for (int p = 0; p < count; ++p) {
        for (int j = 0; j < channels; ++j) planar[j][p] = c[p * channels + j];
      }
    }
    for (int g = 0; g < groups; ++g) {
      T* __restrict logit = logits + g * kForceBlock;
      for (int j = 0; j < channels; ++j) {
        const T reference = group_colour[g * channels + j];
        const T* channel = planar[j];
        for (int p = 0; p < count; ++p) {
          const T difference = channel[p] - reference;
          logit[p] = j == 0 ? difference * difference : logit[p] + difference * difference;
        }
      }
      for (int p = 0; p < count; ++p) logit[p] = -sharpness * logit[p];
    }
    // The weights, in place of the logits.
    if (groups == 2) {  // forces._two_group_weights
      T* __restrict first_weight = logits;
      T* __restrict second_weight = logits + kForceBlock;
      for (int p = 0; p < count; ++p) {
        const T gap = first_weight[p] - second_weight[p];
        const bool ahead = gap >= T(0);
        const T e = exp_of(ahead ? -gap : gap);
        const T larger = T(1) / (T(1) + e);
        const T smaller = e * larger;
        first_weight[p] = ahead ? larger : smaller;
        second_weight[p] = ahead ? smaller : larger;
      }
    } else if (groups > 2) {  // the softmax shifted by the largest logit
      T largest[kForceBlock], total[kForceBlock];
      for (int p = 0; p < count; ++p) largest[p] = logits[p];
      for (int g = 1; g < groups; ++g) {
        const T* logit = logits + g * kForceBlock;
        // jnp.maximum: a NaN on either side gives NaN.
        for (int p = 0; p < count; ++p) {
          const T a = largest[p], b = logit[p];
          largest[p] = (a != a || b != b) ? a + b : (a > b ? a : b);
        }
      }
      for (int g = 0; g < groups; ++g) {
        T* __restrict logit = logits + g * kForceBlock;
        for (int p = 0; p < count; ++p) logit[p] = exp_of(logit[p] - largest[p]);
        for (int p = 0; p < count; ++p) total[p] = g == 0 ? logit[p] : total[p] + logit[p];
      }
      for (int g = 0; g < groups; ++g) {
        T* __restrict weight = logits + g * kForceBlock;
        for (int p = 0; p < count; ++p) weight[p] = weight[p] / total[p];
      }
    } else {  // one group: softmax of one logit (NaN where it is not finite)
      for (int p = 0; p < count; ++p) {
        const T shifted = logits[p] - logits[p];
        logits[p] = exp_of(shifted) / exp_of(shifted);
      }
    }
    T* o = out + first * D;
    for (int k = 0; k < D; ++k) {
      T component[kForceBlock];
      for (int p = 0; p < count; ++p) component[p] = gravity[k];
      for (int g = 0; g < groups; ++g) {
        const T a = group_accel[g * D + k];
        const T* weight = logits + g * kForceBlock;
        for (int p = 0; p < count; ++p) component[p] = component[p] + weight[p] * a;
      }
      for (int p = 0; p < count; ++p) o[p * D + k] = component[p];
    }
  }
}

template <ffi::DataType DT>
ffi::Error accelerate_call(ffi::Buffer<DT> colour, ffi::Buffer<DT> group_colour,
                           ffi::Buffer<DT> group_accel, ffi::Buffer<DT> gravity,
                           ffi::Buffer<DT> sharpness, ffi::Result<ffi::Buffer<DT>> out) {
  using T = ffi::NativeType<DT>;
  const auto cd = colour.dimensions();
  const auto gc = group_colour.dimensions();
  const auto ga = group_accel.dimensions();
  const auto od = out->dimensions();
  if (cd.size() != 2 || gc.size() != 2 || ga.size() != 2 || gc[1] != cd[1] || ga[0] != gc[0] ||
      gc[0] < 1 || cd[1] < 1 || cd[1] > kMaxColourChannels || (ga[1] != 2 && ga[1] != 3)) {
    return ffi::Error::InvalidArgument(
        "force kernel: colour [N, K], group_colour [G, K], group_accel [G, d], K 1 to 4, d 2 "
        "or 3");
  }
  if (gravity.element_count() != static_cast<size_t>(ga[1]) || sharpness.element_count() != 1 ||
      od.size() != 2 || od[0] != cd[0] || od[1] != ga[1]) {
    return ffi::Error::InvalidArgument("force kernel: gravity [d], sharpness [], result [N, d]");
  }
  const int64_t points = cd[0];
  const int channels = static_cast<int>(cd[1]);
  const int groups = static_cast<int>(gc[0]);
  const int dim = static_cast<int>(ga[1]);
  const T sharp = sharpness.typed_data()[0];
  const auto run = [&](auto d) {
    std::vector<T> logits(static_cast<size_t>(groups) * kForceBlock);
    accelerate_all<T, decltype(d)::value>(colour.typed_data(), points, channels, groups,
                                          group_colour.typed_data(), group_accel.typed_data(),
                                          gravity.typed_data(), sharp, logits.data(),
                                          out->typed_data());
  };
  if (dim == 2) {
    run(std::integral_constant<int, 2>{});
  } else {
    run(std::integral_constant<int, 3>{});
  }
  return ffi::Error::Success();
}

}  // namespace

#define JAXFLIP_MARK(name, DT)                                              \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(name, mark_call<DT>,                        \
                                ffi::Ffi::Bind()                            \
                                    .Arg<ffi::Buffer<DT>>()                 \
                                    .Arg<ffi::Buffer<ffi::PRED>>()          \
                                    .Arg<ffi::Buffer<ffi::PRED>>()          \
                                    .Ret<ffi::Buffer<ffi::PRED>>()          \
                                    .Attr<ffi::Span<const double>>("origin") \
                                    .Attr<double>("dx"));

JAXFLIP_MARK(JaxflipMarkFluidF32, ffi::F32)
JAXFLIP_MARK(JaxflipMarkFluidF64, ffi::F64)

#define JAXFLIP_MOVE(name, DT)                                              \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(name, move_call<DT>,                        \
                                ffi::Ffi::Bind()                            \
                                    .Ctx<ffi::ThreadPool>()                 \
                                    .Arg<ffi::Buffer<DT>>()                 \
                                    .Arg<ffi::Buffer<DT>>()                 \
                                    .Arg<ffi::Buffer<DT>>()                 \
                                    .Arg<ffi::Buffer<ffi::PRED>>()          \
                                    .Arg<ffi::Buffer<DT>>()                 \
                                    .Arg<ffi::Buffer<DT>>()                 \
                                    .Arg<ffi::Buffer<DT>>()                 \
                                    .Ret<ffi::Buffer<DT>>()                 \
                                    .Ret<ffi::Buffer<DT>>()                 \
                                    .Attr<ffi::Span<const double>>("low")   \
                                    .Attr<ffi::Span<const double>>("high")  \
                                    .Attr<int64_t>("response"));

JAXFLIP_MOVE(JaxflipMoveParticlesF32, ffi::F32)
JAXFLIP_MOVE(JaxflipMoveParticlesF64, ffi::F64)

#define JAXFLIP_ACCELERATE(name, DT)                                        \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(name, accelerate_call<DT>,                  \
                                ffi::Ffi::Bind()                            \
                                    .Arg<ffi::Buffer<DT>>()                 \
                                    .Arg<ffi::Buffer<DT>>()                 \
                                    .Arg<ffi::Buffer<DT>>()                 \
                                    .Arg<ffi::Buffer<DT>>()                 \
                                    .Arg<ffi::Buffer<DT>>()                 \
                                    .Ret<ffi::Buffer<DT>>());

JAXFLIP_ACCELERATE(JaxflipAccelerationsF32, ffi::F32)
JAXFLIP_ACCELERATE(JaxflipAccelerationsF64, ffi::F64)
