// Handing work to one of XLA's own threads, and splitting a pass over points between it and
// the calling thread (shared by hat_kernel.cc, particle_kernel.cc and vcycle_kernel.cc).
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

// A task on XLA's intra-op pool that the call which scheduled it can take back until it
// starts. XLA promises neither that a task runs in parallel nor that it runs before the call
// returns, and Schedule runs it inline where it cannot queue it (no pool; perhaps a full
// queue). So: a task that starts after it was taken back returns without touching `work`,
// which may therefore live on the caller's stack; and a task run on the caller's own thread
// gives itself up, since work that waits on the caller (the solve's helper loop) would
// never return there. The caller's thread can only run it late, after the call, when it is
// taken back anyway.
class PoolTask {
 public:
  template <typename Work>
  PoolTask(xla::ffi::ThreadPool& pool, Work* work)
      : state_(std::make_shared<std::atomic<int>>(kWaiting)) {
    const std::thread::id caller = std::this_thread::get_id();
    pool.Schedule([state = state_, work, caller] {
      const int claim = std::this_thread::get_id() == caller ? kTakenBack : kRunning;
      int expected = kWaiting;
      if (!state->compare_exchange_strong(expected, claim, std::memory_order_acq_rel) ||
          claim == kTakenBack) {
        return;
      }
      (*work)();
      state->store(kDone, std::memory_order_release);
    });
  }

  // True if the task had not started (it never will: the caller does its work), false if
  // it has; then wait() for it.
  bool take_back() {
    int seen = kWaiting;
    return state_->compare_exchange_strong(seen, kTakenBack, std::memory_order_acq_rel) ||
           seen == kTakenBack;
  }

  // Until a task that started has finished; its writes are then visible here.
  void wait() const {
    for (int spins = 0; state_->load(std::memory_order_acquire) != kDone; ++spins) {
      if (spins < 4096) {
        spin_pause();
      } else {
        std::this_thread::yield();
      }
    }
  }

 private:
  enum : int { kWaiting = 0, kRunning = 1, kDone = 2, kTakenBack = 3 };
  std::shared_ptr<std::atomic<int>> state_;  // shared with the task, which may outlive us
};

// Runs body(begin, end, part) over the points [0, points): all on this thread (part 0)
// below 2 kMinPointsPerThread points, else the first half here (part 0) and the second
// half (part 1) as a PoolTask on XLA's intra-op pool, whose threads are already running (in
// the step's split passes the pool's thread took the half 91 % of the time), where a new
// std::thread cost ~50 us a call (performance.md, section 35). If the pool has not started
// the second half by the time the first is done, this thread takes it back and runs it.
// Part 1 is always the same points whichever thread runs it, so results do not depend on
// the scheduling. Returns whether the pass was split (part 1 ran, on either thread).
template <typename Body>
bool over_two_threads(xla::ffi::ThreadPool& pool, int64_t points, Body&& body) {
  if (!splits(points)) {
    body(int64_t{0}, points, 0);
    return false;
  }
  const int64_t half = points / 2;
  auto second = [&] { body(half, points, 1); };
  PoolTask task(pool, &second);
  body(int64_t{0}, half, 0);
  if (task.take_back()) {
    second();
  } else {
    task.wait();
  }
  return true;
}

}  // namespace jaxflip
