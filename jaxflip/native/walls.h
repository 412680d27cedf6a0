// The wall response of a particle that left the box [low, high], shared by the particles'
// move (particle_kernel.cc) and the fused update from the grid (hat_kernel.cc): the
// operations of collide.collision_response, rounded as XLA:CPU rounds them (see
// particle_kernel.cc's header comment).
#pragma once

#include <cmath>
#include <cstdint>

namespace jaxflip {

enum Response : int64_t { kReflect = 0, kThesis = 1 };

// a < b ? b : a and b < a ? b : a: a NaN in a is kept, as by jnp.maximum and jnp.minimum
// with a finite bound b.
template <typename T>
inline T keep_nan_max(T a, T b) {
  return a < b ? b : a;
}

template <typename T>
inline T keep_nan_min(T a, T b) {
  return b < a ? b : a;
}

// a * b + c, rounded once where XLA:CPU would contract it into a multiply-add (a CPU with
// FMA instructions), else rounded twice, as XLA does there.
template <typename T>
inline T mul_add(T a, T b, T c) {
#if defined(__FMA__) || defined(__aarch64__)
  return std::fma(a, b, c);
#else
  return a * b + c;
#endif
}

// The response of a particle that touches a wall: v_out = response(v, n), x_out clipped.
template <typename T, int D, Response R>
inline void respond(const T* xp, const T* vp, T damping, T friction, const T* low,
                    const T* high, T* x_out, T* v_out) {
  T n[D];
  T norm2 = T(0);
  for (int k = 0; k < D; ++k) {
    n[k] = static_cast<T>(xp[k] < low[k]) - static_cast<T>(xp[k] > high[k]);
    norm2 = k == 0 ? n[k] * n[k] : norm2 + n[k] * n[k];
  }
  const T length = std::sqrt(norm2);  // norm2 >= 1: a wall is touched
  for (int k = 0; k < D; ++k) n[k] = n[k] / length;

  if (R == kThesis) {
    T reversed[D];
    T inward = T(0);
    for (int k = 0; k < D; ++k) {
      reversed[k] = -damping * vp[k];
      inward = k == 0 ? reversed[k] * n[k] : mul_add(reversed[k], n[k], inward);
    }
    const T still_inward = keep_nan_min(inward, T(0));
    for (int k = 0; k < D; ++k) v_out[k] = mul_add(-still_inward, n[k], reversed[k]);
  } else {
    T normal_speed = T(0);
    for (int k = 0; k < D; ++k) {
      normal_speed = k == 0 ? vp[k] * n[k] : mul_add(vp[k], n[k], normal_speed);
    }
    const T new_normal = normal_speed < T(0) ? -damping * normal_speed : normal_speed;
    for (int k = 0; k < D; ++k) {
      const T tangential = mul_add(-normal_speed, n[k], vp[k]);
      v_out[k] = mul_add(T(1) - friction, tangential, new_normal * n[k]);
    }
  }
  for (int k = 0; k < D; ++k) x_out[k] = keep_nan_min(keep_nan_max(xp[k], low[k]), high[k]);
}

// x' = live ? x + dt u : x, then, for a live particle that touches a wall, the response:
// the end of a substep's advection for one particle (`move_range`'s body).
template <typename T, int D, Response R>
inline void move_one(const T* x, const T* u, const T* v, bool live, T dt, T damping,
                     T friction, const T* low, const T* high, T* x_out, T* v_out) {
  T xp[D];
  bool touches = false;
  for (int k = 0; k < D; ++k) {
    const T moved = mul_add(dt, u[k], x[k]);
    xp[k] = live ? moved : x[k];
    touches = touches || xp[k] < low[k] || xp[k] > high[k];
  }
  if (live && touches) {
    respond<T, D, R>(xp, v, damping, friction, low, high, x_out, v_out);
  } else {
    for (int k = 0; k < D; ++k) {
      x_out[k] = xp[k];
      v_out[k] = v[k];
    }
  }
}

}  // namespace jaxflip
