// Splitting a pass over points between the calling thread and one of XLA's own threads
// (shared by hat_kernel.cc and particle_kernel.cc).
#pragma once

#include <atomic>
#include <cstdint>
#include <memory>
#include <thread>

#include "xla/ffi/api/ffi.h"

#if defined(__x86_64__) || defined(__i386__)
#include <immintrin.h>
#endif

namespace jaxflip {

// A pass splits from 2 kMinPointsPerThread points. With a new std::thread per call (~50 us)
// the split paid only from 64k points; handed to XLA's pool, it pays at 2D 128^2 and 3D
// 32^3 (16k and 25k particles), and 1,024 a thread made no difference this machine's noise
// let me see (performance.md, section 35).
constexpr int64_t kMinPointsPerThread = 4096;

// Whether over_two_threads splits a pass over this many points (callers that size buffers
// for the second part ask the same question).
inline bool splits(int64_t points) { return points >= 2 * kMinPointsPerThread; }

inline void spin_pause() {
#if defined(__x86_64__) || defined(__i386__)
  _mm_pause();
#endif
}

// Runs body(begin, end, part) over the points [0, points): all on this thread (part 0)
// below 2 kMinPointsPerThread points, else the first half here (part 0) and the second
// half (part 1) on a thread of XLA's intra-op pool, whose threads are already running (in
// the step's split passes the pool's thread took the half 91 % of the time), where a new
// std::thread cost ~50 us a call (performance.md, section 35). XLA promises neither that
// the task runs in parallel nor that it runs before this call returns, so the second half
// goes to whichever thread claims it first: the pool's, or this one once its own half is
// done. A task that arrives after this call took its half back finds it claimed and
// returns without touching `body`. Part 1 is always the same points whichever thread runs
// it, so results do not depend on the scheduling. Returns whether the pass was split (part
// 1 ran, on either thread).
template <typename Body>
bool over_two_threads(xla::ffi::ThreadPool& pool, int64_t points, Body&& body) {
  if (!splits(points)) {
    body(int64_t{0}, points, 0);
    return false;
  }
  const int64_t half = points / 2;
  enum : int { kWaiting = 0, kTakenByPool = 1, kDone = 2, kTakenBack = 3 };
  auto state = std::make_shared<std::atomic<int>>(kWaiting);
  auto* second = &body;
  pool.Schedule([state, second, half, points] {
    int expected = kWaiting;
    if (!state->compare_exchange_strong(expected, kTakenByPool, std::memory_order_acq_rel)) {
      return;  // taken back: the caller may have returned, so `second` is not touched
    }
    (*second)(half, points, 1);
    state->store(kDone, std::memory_order_release);
  });
  body(int64_t{0}, half, 0);
  int expected = kWaiting;
  if (state->compare_exchange_strong(expected, kTakenBack, std::memory_order_acq_rel)) {
    body(half, points, 1);
    return true;
  }
  for (int spins = 0; state->load(std::memory_order_acquire) != kDone; ++spins) {
    if (spins < 4096) {
      spin_pause();
    } else {
      std::this_thread::yield();
    }
  }
  return true;
}

}  // namespace jaxflip
