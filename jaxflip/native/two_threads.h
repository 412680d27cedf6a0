// Splitting a pass over points between the calling thread and one more (shared by
// hat_kernel.cc and particle_kernel.cc).
#pragma once

#include <cstdint>
#include <system_error>
#include <thread>

namespace jaxflip {

constexpr int64_t kMinPointsPerThread = 32768;

// Runs body(begin, end, part) over the points [0, points): all on this thread (part 0)
// below ~64k points, where a thread start (~50 us) is not worth it, else the second half on
// a second thread (part 1). Returns whether part 1 ran.
template <typename Body>
bool over_two_threads(int64_t points, Body&& body) {
  if (points < 2 * kMinPointsPerThread) {
    body(int64_t{0}, points, 0);
    return false;
  }
  const int64_t half = points / 2;
  std::thread worker;
  try {
    worker = std::thread([&] { body(half, points, 1); });
  } catch (const std::system_error&) {  // no thread to be had: all points on this one
    body(int64_t{0}, points, 0);
    return false;
  }
  body(int64_t{0}, half, 0);
  worker.join();
  return true;
}

}  // namespace jaxflip
