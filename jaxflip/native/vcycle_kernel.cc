// One multigrid V-cycle z = M^-1 r of the pressure system: an XLA FFI custom call for the CPU.
// It computes what jaxflip/multigrid.py's `v_cycle` computes (damped Jacobi smoothing,
// cell-centred linear prolongation P, restriction 2^(2-d) P^T, Jacobi sweeps on the coarsest
// level), from the hierarchy `multigrid.build_hierarchy` made, in one call: XLA:CPU runs the
// same cycle as ~40 small loops per level, each a pass over memory, and at 3D 64^3 the
// solve was more than half of the step (experiments/results/performance.md, section 12).
//
// Arguments: r [*shape], then per level, fine to coarse, its diagonal (0 off the cells that
// are solved for: the zero marks them) and its d face-coefficient arrays; the attribute omega
// is the Jacobi damping. The smoother computes omega / diagonal where it needs it rather than
// reading it from a second array: one stream fewer in every sweep. A 2D grid is handled as a
// 3D one with one cell along a leading axis that has no faces. The preconditioner is never
// differentiated (it is only applied inside `lax.custom_linear_solve`), so only values are
// computed here. `JaxflipMGPCG*` runs the whole preconditioned CG around the cycle.
//
// Only the solved cells change, so every pass after a call's first (which clears the last
// call's spans in the scratch and finds, per row, the span from its first to its last solved
// cell, widened to whole vectors) runs over those spans alone. A liquid fills a small part
// of its box (a 3D dam break ~10 % of the cells), and sweeping whole rows had made the solve
// 3x slower than it needed to be.
#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <optional>
#include <thread>
#include <type_traits>
#include <vector>

#include "two_threads.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

// Passes over a level's solved cells split between two threads from this many solved
// cells; passes over all of a level's cells (the zeroing at the start of a call) from
// kParallelRowCells cells. Below that a pass takes ~10-20 us, and splitting it from 2,048
// cells made the 2D 128^2 step slower (performance.md, sections 27 and 35).
constexpr int64_t kParallelCells = 16384;
constexpr int64_t kParallelRowCells = 131072;

// ---------------------------------------------------------------------------------------
// Two threads for the passes of one call. The calling thread and a helper, a task on one of
// XLA's intra-op threads, claim chunks of a pass from one atomic word holding (pass number,
// chunk count, next chunk), so a helper that is slow to start, or never starts, only means
// the caller does more chunks itself; the caller returns from a pass once every chunk of it
// is done. The helper is a PoolTask (two_threads.h): at the end of the call the team takes
// it back if it has not started, or waits for it to leave its loop.
class Team {
 public:
  explicit Team(ffi::ThreadPool& pool) : pool_(pool) {}
  Team(const Team&) = delete;
  Team& operator=(const Team&) = delete;
  ~Team() {
    if (!helper_) return;
    stop_.store(true, std::memory_order_release);
    if (!helper_->take_back()) helper_->wait();  // a running helper leaves its loop
  }

  void start() { helper_.emplace(pool_, &loop_); }  // once per call

  // Calls f(chunk) for chunk in [0, chunks), on both threads once the helper runs.
  // The helper is scheduled with the first pass of two or more chunks: a call whose passes
  // are all small never asks XLA for a thread.
  template <typename F>
  void run(int64_t chunks, const F& f) {
    if (chunks >= 2 && !helper_) start();
    if (chunks < 2) {
      for (int64_t c = 0; c < chunks; ++c) f(c);
      return;
    }
    const uint64_t pass = ++pass_ & kPassMask;
    jobs_[pass & 1] = Job{&call<F>, &f};
    done_.store(0, std::memory_order_relaxed);
    claim_.store((pass << 48) | (static_cast<uint64_t>(chunks) << 24), std::memory_order_release);
    int64_t mine = 0;
    for (;;) {
      const uint64_t word = claim_.fetch_add(1, std::memory_order_acq_rel);
      const int64_t chunk = static_cast<int64_t>(word & kFieldMask);
      if (chunk >= chunks) break;
      f(chunk);
      ++mine;
    }
    done_.fetch_add(mine, std::memory_order_acq_rel);
    while (done_.load(std::memory_order_acquire) < chunks) std::this_thread::yield();
  }

 private:
  struct Job {
    void (*fn)(const void*, int64_t);
    const void* ctx;
  };
  template <typename F>
  static void call(const void* ctx, int64_t chunk) {
    (*static_cast<const F*>(ctx))(chunk);
  }

  void work() {
    uint64_t seen = 0;
    int idle = 0;
    while (!stop_.load(std::memory_order_acquire)) {
      uint64_t word = claim_.load(std::memory_order_acquire);
      const uint64_t pass = word >> 48;
      const int64_t chunks = static_cast<int64_t>((word >> 24) & kFieldMask);
      if (pass == seen || static_cast<int64_t>(word & kFieldMask) >= chunks) {
        // Nothing to claim: spin briefly, then give the core away.
        if (++idle > 64) std::this_thread::yield();
        continue;
      }
      idle = 0;
      word = claim_.fetch_add(1, std::memory_order_acq_rel);
      const int64_t chunk = static_cast<int64_t>(word & kFieldMask);
      if (chunk < static_cast<int64_t>((word >> 24) & kFieldMask)) {
        // The pass cannot end before this chunk is done, so its job is still published.
        const Job job = jobs_[(word >> 48) & 1];
        job.fn(job.ctx, chunk);
        done_.fetch_add(1, std::memory_order_acq_rel);
      } else {
        seen = word >> 48;
      }
    }
  }

  static constexpr uint64_t kFieldMask = (uint64_t{1} << 24) - 1;
  static constexpr uint64_t kPassMask = (uint64_t{1} << 16) - 1;
  std::atomic<uint64_t> claim_{0};
  std::atomic<int64_t> done_{0};
  struct Loop {
    Team* team;
    void operator()() const { team->work(); }
  };
  ffi::ThreadPool& pool_;
  Loop loop_{this};
  std::optional<jaxflip::PoolTask> helper_;
  std::atomic<bool> stop_{false};
  uint64_t pass_ = 0;
  Job jobs_[2] = {};
};

// ---------------------------------------------------------------------------------------
// A row (i, j) of a level: along axes 0 and 1.
struct RowIndex {
  int32_t i, j;
};

// One level of the hierarchy. Cell arrays are row-major [n0, n1, n2]; the iterates z live in
// a copy with a zero halo of one cell on each side of the axes that have faces (the domain
// outside the grid is p = 0, and non-fluid cells stay 0), so the stencil needs no branches.
template <typename T>
struct Level {
  int64_t n[3];
  bool axis0;         // false for a 2D grid (one cell along axis 0, no faces there)
  T omega;            // Jacobi damping
  const T* diagonal;  // [n0 n1 n2], 0 off the solved cells
  const T* face[3];   // face[a]: [n + e_a], nullptr where the axis has no faces
  T* z;               // padded iterate
  T* z_next;          // padded, the other half of the Jacobi ping-pong
  T* r;               // right-hand side [n0 n1 n2] (level 0: the input)
  T* residual;        // [n0 n1 n2]
  // The solved cells of row q = i n1 + j lie in [lo[q], hi[q]); `active` lists the rows with
  // any, as (i, j) (so that no pass divides to find them), and `active_cells` counts the
  // cells of their spans. Every pass but the zeroing at the start of a call runs over these
  // spans only: a dam break solves for ~10 % of a 3D box, and everything outside the spans
  // stays 0 (see `zero_and_find_spans`). The vectors are the scratch's (`Scratch`), lent to
  // the call: at the next call's start they still hold this call's spans, the only cells it
  // wrote.
  std::vector<int32_t> lo, hi;
  std::vector<RowIndex> active;
  int64_t active_cells = 0;

  int64_t cells() const { return n[0] * n[1] * n[2]; }
  int64_t rows() const { return n[0] * n[1]; }
  int64_t pad0() const { return axis0 ? 1 : 0; }
  int64_t padded_cells() const { return (n[0] + 2 * pad0()) * (n[1] + 2) * (n[2] + 2); }
  int64_t padded_row(int64_t i, int64_t j) const {
    return ((i + pad0()) * (n[1] + 2) + (j + 1)) * (n[2] + 2) + 1;
  }
};

// omega / diagonal on a solved cell, 0 elsewhere (written as selects around an unconditional
// division, so that the loops around it vectorise).
template <typename T>
inline T inverse_diagonal(T omega, T d) {
  const T safe = d > T(0) ? d : T(1);
  return d > T(0) ? omega / safe : T(0);
}

// At most this many chunks per pass (two threads claim them).
constexpr int64_t kMaxChunks = 16;

// Sums f(item) over items [0, count), split into `chunks` (<= kMaxChunks) contiguous ranges
// for the team; the ranges' sums are added in a fixed order, so the result does not depend
// on which thread took which range. f may return void (then this is a plain loop).
template <typename F>
double sum_chunks(Team& team, int64_t count, int64_t chunks, const F& f) {
  double partial[kMaxChunks] = {};
  team.run(chunks, [&](int64_t chunk) {
    double sum = 0.0;
    for (int64_t item = count * chunk / chunks; item < count * (chunk + 1) / chunks; ++item) {
      if constexpr (std::is_void_v<decltype(f(item))>) {
        f(item);
      } else {
        sum += f(item);
      }
    }
    partial[chunk] = sum;
  });
  double total = 0.0;
  for (int64_t c = 0; c < chunks; ++c) total += partial[c];
  return total;
}

// Chunks of a level's rows: kMaxChunks for large levels, else one.
template <typename T>
int64_t row_chunks(const Level<T>& level) {
  return level.cells() >= kParallelRowCells ? std::min<int64_t>(level.rows(), kMaxChunks) : 1;
}

// Chunks of a level's rows with solved cells: kMaxChunks once their spans hold enough
// cells, else one (none without solved cells).
template <typename T>
int64_t span_chunks(const Level<T>& level) {
  const int64_t rows = static_cast<int64_t>(level.active.size());
  return std::min<int64_t>(rows, level.active_cells >= kParallelCells ? kMaxChunks : 1);
}

// row(i, j) over every row of a level, summed where it returns a value.
template <typename T, typename F>
double sum_rows(Team& team, const Level<T>& level, const F& row) {
  return sum_chunks(team, level.rows(), row_chunks(level),
                    [&](int64_t q) { return row(q / level.n[1], q % level.n[1]); });
}

// row(i, j, lo, hi) over the rows with solved cells, [lo, hi) their span, summed where it
// returns a value.
template <typename T, typename F>
double sum_spans(Team& team, const Level<T>& level, const F& row) {
  return sum_chunks(team, static_cast<int64_t>(level.active.size()), span_chunks(level),
                    [&](int64_t a) {
                      const RowIndex row_index = level.active[a];
                      const int64_t q = row_index.i * level.n[1] + row_index.j;
                      return row(row_index.i, row_index.j, level.lo[q], level.hi[q]);
                    });
}

template <typename T, typename F>
void for_rows(Team& team, const Level<T>& level, const F& row) {
  sum_rows(team, level, row);
}

template <typename T, typename F>
void for_spans(Team& team, const Level<T>& level, const F& row) {
  sum_spans(team, level, row);
}

// (A z) along row (i, j) into out[lo .. hi): diagonal * z - sum over faces of c_f z_nb.
template <typename T>
inline void apply_row(const Level<T>& L, const T* z, int64_t i, int64_t j, int64_t lo, int64_t hi,
                      T* out) {
  const int64_t n1 = L.n[1], n2 = L.n[2];
  const int64_t cell = (i * n1 + j) * n2;
  const T* zc = z + L.padded_row(i, j);
  const T* d = L.diagonal + cell;
  const T* c2 = L.face[2] + (i * n1 + j) * (n2 + 1);
  const T* c1 = L.face[1] + (i * (n1 + 1) + j) * n2;
  const T* zj_lo = zc - (n2 + 2);
  const T* zj_hi = zc + (n2 + 2);
  for (int64_t k = lo; k < hi; ++k) {
    out[k] = d[k] * zc[k] - c2[k] * zc[k - 1] - c2[k + 1] * zc[k + 1] - c1[k] * zj_lo[k] -
             c1[k + n2] * zj_hi[k];
  }
  if (L.axis0) {
    const int64_t plane = (n1 + 2) * (n2 + 2);
    const T* c0 = L.face[0] + cell;
    const T* zi_lo = zc - plane;
    const T* zi_hi = zc + plane;
    for (int64_t k = lo; k < hi; ++k) {
      out[k] -= c0[k] * zi_lo[k] + c0[k + n1 * n2] * zi_hi[k];
    }
  }
}

// The largest row of any level, for the per-row scratch of A z.
constexpr int64_t kMaxRow = 4096;

// z_next = z + omega / diagonal * (r - A z) on the solved cells (everywhere else both stay
// 0); then z and z_next swap.
template <typename T>
void jacobi_sweep(Team& team, Level<T>& L) {
  for_spans(team, L, [&](int64_t i, int64_t j, int64_t lo, int64_t hi) {
    T az[kMaxRow];
    apply_row(L, L.z, i, j, lo, hi, az);
    const int64_t cell = (i * L.n[1] + j) * L.n[2];
    const T* __restrict__ zc = L.z + L.padded_row(i, j);
    T* __restrict__ out = L.z_next + L.padded_row(i, j);
    const T* __restrict__ d = L.diagonal + cell;
    const T* __restrict__ r = L.r + cell;
    const T omega = L.omega;
    for (int64_t k = lo; k < hi; ++k) {
      out[k] = zc[k] + inverse_diagonal(omega, d[k]) * (r[k] - az[k]);
    }
  });
  std::swap(L.z, L.z_next);
}

// The first sweep from z = 0 needs no operator: z = omega / diagonal * r.
template <typename T>
void jacobi_from_zero(Team& team, Level<T>& L) {
  for_spans(team, L, [&](int64_t i, int64_t j, int64_t lo, int64_t hi) {
    const int64_t cell = (i * L.n[1] + j) * L.n[2];
    T* __restrict__ out = L.z + L.padded_row(i, j);
    const T* __restrict__ d = L.diagonal + cell;
    const T* __restrict__ r = L.r + cell;
    for (int64_t k = lo; k < hi; ++k) out[k] = inverse_diagonal(L.omega, d[k]) * r[k];
  });
}

template <typename T>
void residual(Team& team, Level<T>& L) {
  for_spans(team, L, [&](int64_t i, int64_t j, int64_t lo, int64_t hi) {
    T az[kMaxRow];
    apply_row(L, L.z, i, j, lo, hi, az);
    const int64_t cell = (i * L.n[1] + j) * L.n[2];
    // Local restrict pointers: through the level's members the loop did not vectorise.
    const T* __restrict__ d = L.diagonal + cell;
    const T* __restrict__ r = L.r + cell;
    T* __restrict__ out = L.residual + cell;
    for (int64_t k = lo; k < hi; ++k) out[k] = d[k] > T(0) ? r[k] - az[k] : T(0);
  });
}

// The weights of restriction along one axis: which fine cells feed coarse cell I, and how
// much. P^T of `prolong_axis`: fine 2I and 2I+1 give 3/4, fine 2I-1 and 2I+2 give 1/4, and
// the clamped end cells give their outer 1/4 to themselves.
template <typename T>
struct Taps {
  int count = 0;
  int64_t fine[4];
  T weight[4];
  void add(int64_t i, T w, int64_t n_fine) {
    if (i < 0 || i >= n_fine) return;
    for (int t = 0; t < count; ++t) {
      if (fine[t] == i) {
        weight[t] += w;
        return;
      }
    }
    fine[count] = i;
    weight[count++] = w;
  }
};

template <typename T>
std::vector<Taps<T>> restriction_taps(int64_t n_coarse, int64_t n_fine) {
  std::vector<Taps<T>> taps(n_coarse);
  for (int64_t i = 0; i < n_fine; ++i) {  // scatter each fine cell's prolongation weights
    const int64_t I = i / 2;
    const int64_t J = (i % 2 == 0) ? std::max<int64_t>(I - 1, 0)
                                   : std::min<int64_t>(I + 1, n_coarse - 1);
    taps[I].add(i, T(0.75), n_fine);
    taps[J].add(i, T(0.25), n_fine);
  }
  return taps;
}

// coarse.r = 2^(2-d) P^T fine.residual on the coarse level's solved cells, 0 elsewhere. Per
// coarse row, the fine rows that feed it are summed with their axis-0 and axis-1 weights
// (contiguous, vectorised), and the sum is then restricted along the row.
template <typename T>
void restrict_residual(Team& team, const Level<T>& fine, Level<T>& coarse, T scale) {
  std::vector<Taps<T>> taps[2];  // axes 0 and 1; along the row the pattern is fixed
  for (int a = 0; a < 2; ++a) taps[a] = restriction_taps<T>(coarse.n[a], fine.n[a]);
  const int64_t f1 = fine.n[1], f2 = fine.n[2];
  for_spans(team, coarse, [&](int64_t I, int64_t J, int64_t lo, int64_t hi) {
    // rows[1 + k] is fine cell k; rows[0] and everything past the row's end stay zero. The
    // coarse cells [lo, hi) read rows[2 lo .. 2 hi + 2), which hold fine cells 2 lo - 1 ..
    // 2 hi (those inside the row).
    T rows[kMaxRow + 4];
    const int64_t k_lo = std::max<int64_t>(2 * lo - 1, 0);
    const int64_t k_hi = std::min<int64_t>(2 * hi + 1, f2);
    for (int64_t k = 2 * lo; k < 2 * hi + 2; ++k) rows[k] = T(0);
    const Taps<T>& a = taps[0][I];
    const Taps<T>& b = taps[1][J];
    for (int ta = 0; ta < a.count; ++ta) {
      for (int tb = 0; tb < b.count; ++tb) {
        const T w = a.weight[ta] * b.weight[tb];
        const T* __restrict__ row = fine.residual + (a.fine[ta] * f1 + b.fine[tb]) * f2;
        for (int64_t k = k_lo; k < k_hi; ++k) rows[1 + k] += w * row[k];
      }
    }
    // Along the row: coarse K takes 1/4, 3/4, 3/4, 1/4 of fine 2K-1 .. 2K+2 (zero outside
    // the fine row), and the clamped end cells give their outer 1/4 to themselves.
    const int64_t c2 = coarse.n[2];
    const int64_t cell = (I * coarse.n[1] + J) * c2;
    const T* __restrict__ solved = coarse.diagonal + cell;
    T* __restrict__ out = coarse.r + cell;
    for (int64_t K = lo; K < hi; ++K) {
      const T sum = T(0.25) * rows[2 * K] + T(0.75) * (rows[2 * K + 1] + rows[2 * K + 2]) +
                    T(0.25) * rows[2 * K + 3];
      out[K] = solved[K] > T(0) ? scale * sum : T(0);
    }
    if (lo == 0 && solved[0] > T(0)) out[0] += scale * T(0.25) * rows[1];
    if (hi == c2 && 2 * c2 - 1 < f2 && solved[c2 - 1] > T(0)) {
      out[c2 - 1] += scale * T(0.25) * rows[2 * c2];
    }
  });
}

// The two coarse cells that fine cell i interpolates from, with weights 3/4 and 1/4 (the
// second clamped to the grid, as in `prolong_axis`).
inline void prolongation_pair(int64_t i, int64_t n_coarse, int64_t* index) {
  const int64_t I = i / 2;
  index[0] = I;
  index[1] = (i % 2 == 0) ? std::max<int64_t>(I - 1, 0) : std::min<int64_t>(I + 1, n_coarse - 1);
}

// fine.z += P coarse.z on the fine level's solved cells. Per fine row, the four coarse rows
// it interpolates from are blended first (vectorised), then interpolated along the row.
template <typename T>
void prolong_correction(Team& team, Level<T>& fine, const Level<T>& coarse) {
  const T w[2] = {T(0.75), T(0.25)};
  const int64_t n2 = fine.n[2], c2 = coarse.n[2];
  for_spans(team, fine, [&](int64_t i, int64_t j, int64_t lo, int64_t hi) {
    int64_t ia[2], ja[2];
    prolongation_pair(i, coarse.n[0], ia);
    prolongation_pair(j, coarse.n[1], ja);
    // blend[1 + K] is coarse cell K, with copies of the end cells at 0 and c2 + 1: the clamp.
    // The fine pairs K in [lo / 2, pair_hi) read coarse cells K - 1 .. K + 1 of [K_lo, K_hi).
    const int64_t pairs = n2 / 2;
    const int64_t pair_hi = std::min<int64_t>((hi + 1) / 2, pairs);
    const int64_t K_lo = std::max<int64_t>(lo / 2 - 1, 0);
    const int64_t K_hi = std::min<int64_t>(hi / 2 + 2, c2);
    T blend[kMaxRow + 2];
    for (int64_t K = K_lo; K < K_hi; ++K) blend[1 + K] = T(0);
    for (int a = 0; a < 2; ++a) {
      for (int b = 0; b < 2; ++b) {
        const T* __restrict__ row = coarse.z + coarse.padded_row(ia[a], ja[b]);
        const T ww = w[a] * w[b];
        for (int64_t K = K_lo; K < K_hi; ++K) blend[1 + K] += ww * row[K];
      }
    }
    if (K_lo == 0) blend[0] = blend[1];
    if (K_hi == c2) blend[c2 + 1] = blend[c2];
    const int64_t cell = (i * fine.n[1] + j) * n2;
    const T* __restrict__ solved = fine.diagonal + cell;
    T* __restrict__ out = fine.z + fine.padded_row(i, j);
    for (int64_t K = lo / 2; K < pair_hi; ++K) {  // fine 2K and 2K + 1 from coarse K, K -+ 1
      const T even = w[0] * blend[1 + K] + w[1] * blend[K];
      const T odd = w[0] * blend[1 + K] + w[1] * blend[2 + K];
      out[2 * K] += solved[2 * K] > T(0) ? even : T(0);
      out[2 * K + 1] += solved[2 * K + 1] > T(0) ? odd : T(0);
    }
    if (n2 % 2 == 1 && solved[n2 - 1] > T(0)) {  // an odd row ends on an even cell
      out[n2 - 1] += w[0] * blend[1 + pairs] + w[1] * blend[pairs];
    }
  });
}

// Spans are widened to a multiple of this many cells (within the row): the passes' loops
// then run whole vectors, without a scalar remainder. A 3D 32^3 dam break's spans are ~13
// cells long, so most of a pass had been remainder iterations. The cells added are not
// solved for, and every pass leaves such a cell 0: the smoothers scale by omega / diagonal,
// which is 0 there, and the residual, restriction and prolongation write 0 where the
// diagonal is 0.
constexpr int64_t kSpanLanes = 8;

// At the start of a call: the iterates, right-hand sides and residuals of every level set to
// 0, and each row's span of solved cells found from the diagonal. The passes after this only
// write inside the spans, so everything outside them stays 0, as the stencils need. So only
// the last call's spans (`Level::lo`, `hi` on entry; none after the scratch was allocated)
// hold values to clear. Zeroing the whole of every level's four arrays, and the CG's own
// vectors, had been most of a call's fixed cost: a 3D 32^3 dam-break solve stopped after 0
// iterations now takes a fifth less (performance.md, section 39). `padded_extra`, where
// given, is one more padded array of the level (the CG's search direction) cleared on the
// same spans.
template <typename T>
void zero_and_find_spans(Team& team, Level<T>& L, bool zero_r, T* padded_extra = nullptr) {
  const int64_t n2 = L.n[2];
  if (static_cast<int64_t>(L.lo.size()) != L.rows()) {  // fresh scratch: all zero
    L.lo.assign(L.rows(), 0);
    L.hi.assign(L.rows(), 0);
  }
  for_rows(team, L, [&](int64_t i, int64_t j) {
    const int64_t q = i * L.n[1] + j, cell = q * n2;
    T* z = L.z + L.padded_row(i, j);
    T* z_next = L.z_next + L.padded_row(i, j);
    for (int64_t k = L.lo[q]; k < L.hi[q]; ++k) {
      z[k] = z_next[k] = L.residual[cell + k] = T(0);
    }
    if (zero_r) {
      for (int64_t k = L.lo[q]; k < L.hi[q]; ++k) L.r[cell + k] = T(0);
    }
    if (padded_extra != nullptr) {
      T* extra = padded_extra + L.padded_row(i, j);
      for (int64_t k = L.lo[q]; k < L.hi[q]; ++k) extra[k] = T(0);
    }
    const T* d = L.diagonal + cell;
    int64_t lo = 0, hi = n2;
    while (lo < n2 && !(d[lo] > T(0))) ++lo;
    while (hi > lo && !(d[hi - 1] > T(0))) --hi;
    if (lo < hi) {  // widen to whole vectors, moving the start back where the row ends
      const int64_t vectors = (hi - lo + kSpanLanes - 1) / kSpanLanes;
      const int64_t count = std::min<int64_t>(vectors * kSpanLanes, n2);
      lo = std::min<int64_t>(lo, n2 - count);
      hi = lo + count;
    }
    L.lo[q] = static_cast<int32_t>(lo < hi ? lo : 0);
    L.hi[q] = static_cast<int32_t>(lo < hi ? hi : 0);
  });
  L.active.clear();
  L.active_cells = 0;
  for (int64_t q = 0; q < L.rows(); ++q) {
    if (L.hi[q] > L.lo[q]) {
      const auto i = static_cast<int32_t>(q / L.n[1]), j = static_cast<int32_t>(q % L.n[1]);
      L.active.push_back(RowIndex{i, j});
      L.active_cells += L.hi[q] - L.lo[q];
    }
  }
}

template <typename T>
void v_cycle(Team& team, std::vector<Level<T>>& levels, size_t l, int sweeps, int coarse_sweeps,
             T scale) {
  Level<T>& L = levels[l];
  if (l + 1 == levels.size()) {
    jacobi_from_zero(team, L);
    for (int s = 1; s < coarse_sweeps; ++s) jacobi_sweep(team, L);
    return;
  }
  jacobi_from_zero(team, L);
  for (int s = 1; s < sweeps; ++s) jacobi_sweep(team, L);
  residual(team, L);
  restrict_residual(team, L, levels[l + 1], scale);
  v_cycle(team, levels, l + 1, sweeps, coarse_sweeps, scale);
  prolong_correction(team, L, levels[l + 1]);
  for (int s = 0; s < sweeps; ++s) jacobi_sweep(team, L);
}

// A level's spans between calls (see `Level::lo`).
struct Spans {
  std::vector<int32_t> lo, hi;
  std::vector<RowIndex> active;
};

// Scratch kept between calls on the same thread, for the same level shapes: the halos of the
// padded iterates are zeroed when the layout changes and never written afterwards, and the
// levels' spans say where the last call wrote.
template <typename T>
struct Scratch {
  std::vector<int64_t> key;
  std::vector<T> buffer;
  std::vector<Spans> spans;
};

template <typename T>
Scratch<T>& scratch(const std::vector<int64_t>& layout, size_t size, size_t levels) {
  thread_local Scratch<T> s;
  if (s.key != layout || s.buffer.size() != size || s.spans.size() != levels) {
    s.key = layout;
    s.buffer.assign(size, T(0));
    s.spans.assign(levels, Spans{});
  }
  return s;
}

// The hierarchy of one call: levels read from the call's arrays, their iterates and residuals
// in the scratch, plus `extra_cells` more values of scratch for the caller. The levels hold
// the scratch's spans for the call and give them back when it ends.
template <typename T>
struct Hierarchy {
  std::vector<Level<T>> levels;
  T* extra = nullptr;
  Scratch<T>* owner = nullptr;
  Hierarchy() = default;
  Hierarchy(const Hierarchy&) = delete;
  Hierarchy& operator=(const Hierarchy&) = delete;
  ~Hierarchy() {
    if (owner == nullptr) return;
    for (size_t l = 0; l < levels.size(); ++l) lend(levels[l], owner->spans[l]);
  }
  static void lend(Level<T>& level, Spans& spans) {
    std::swap(level.lo, spans.lo);
    std::swap(level.hi, spans.hi);
    std::swap(level.active, spans.active);
  }
};

template <ffi::DataType DT>
ffi::Error read_hierarchy(const ffi::RemainingArgs& arrays, int64_t dim, int64_t sweeps,
                          int64_t coarse_sweeps, double omega, int64_t fine_cells,
                          size_t extra_cells, Hierarchy<ffi::NativeType<DT>>* out) {
  using T = ffi::NativeType<DT>;
  if (dim != 2 && dim != 3) return ffi::Error::InvalidArgument("v-cycle: d must be 2 or 3");
  const size_t per_level = 1 + dim;
  if (arrays.size() == 0 || arrays.size() % per_level != 0) {
    return ffi::Error::InvalidArgument("v-cycle: 1 + d arrays per level");
  }
  if (sweeps < 1 || coarse_sweeps < 1) {
    return ffi::Error::InvalidArgument("v-cycle: sweeps and coarse_sweeps must be >= 1");
  }
  if (!(omega > 0.0 && omega <= 1.0)) {
    return ffi::Error::InvalidArgument("v-cycle: omega must be in (0, 1]");
  }
  const size_t count = arrays.size() / per_level;
  std::vector<Level<T>>& levels = out->levels;
  levels.resize(count);
  size_t workspace = extra_cells;
  std::vector<int64_t> layout = {dim, static_cast<int64_t>(extra_cells)};
  for (size_t l = 0; l < count; ++l) {
    Level<T>& L = levels[l];
    auto get = [&](size_t k) { return arrays.get<ffi::Buffer<DT>>(l * per_level + k); };
    auto diagonal = get(0);
    if (!diagonal.has_value()) {
      return ffi::Error::InvalidArgument("v-cycle: level arrays must match r's precision");
    }
    const auto dims = diagonal->dimensions();
    if (static_cast<int64_t>(dims.size()) != dim) {
      return ffi::Error::InvalidArgument("v-cycle: level arrays must be d-dimensional");
    }
    L.axis0 = dim == 3;
    L.n[0] = dim == 3 ? dims[0] : 1;
    L.n[1] = dims[dim - 2];
    L.n[2] = dims[dim - 1];
    if (L.n[2] > kMaxRow) return ffi::Error::InvalidArgument("v-cycle: at most 4096 cells per row");
    L.omega = static_cast<T>(omega);
    L.diagonal = diagonal->typed_data();
    L.face[0] = nullptr;
    for (int a = 0; a < dim; ++a) {
      auto face = get(1 + a);
      const int64_t n = L.n[3 - dim + a];
      if (!face.has_value() ||
          static_cast<int64_t>(face->element_count()) != L.cells() / n * (n + 1)) {
        return ffi::Error::InvalidArgument("v-cycle: face arrays must be [n + e_a]");
      }
      L.face[3 - dim + a] = face->typed_data();
    }
    workspace += 2 * L.padded_cells() + 2 * L.cells();
    layout.insert(layout.end(), L.n, L.n + 3);
  }
  if (levels[0].cells() != fine_cells) {
    return ffi::Error::InvalidArgument("v-cycle: r and z must have the finest level's shape");
  }
  Scratch<T>& s = scratch<T>(layout, workspace, count);
  T* next = s.buffer.data();
  out->owner = &s;
  for (size_t l = 0; l < count; ++l) {
    Level<T>& L = levels[l];
    Hierarchy<T>::lend(L, s.spans[l]);
    L.z = next;
    L.z_next = next + L.padded_cells();
    next += 2 * L.padded_cells();
    L.r = next;
    next += L.cells();
    L.residual = next;
    next += L.cells();
  }
  out->extra = next;
  return ffi::Error::Success();
}

// Copies a padded fine-level array into a row-major one.
template <typename T>
void unpad(Team& team, const Level<T>& L, const T* padded, T* out) {
  for_rows(team, L, [&](int64_t i, int64_t j) {
    const T* __restrict__ from = padded + L.padded_row(i, j);
    T* __restrict__ to = out + (i * L.n[1] + j) * L.n[2];
    for (int64_t k = 0; k < L.n[2]; ++k) to[k] = from[k];
  });
}

template <ffi::DataType DT>
ffi::Error vcycle_call(ffi::ThreadPool pool, ffi::Buffer<DT> r, ffi::RemainingArgs arrays,
                       ffi::Result<ffi::Buffer<DT>> z, int64_t dim, int64_t sweeps,
                       int64_t coarse_sweeps, double omega) {
  using T = ffi::NativeType<DT>;
  Hierarchy<T> h;
  if (z->element_count() != r.element_count()) {
    return ffi::Error::InvalidArgument("v-cycle: r and z must have the finest level's shape");
  }
  ffi::Error error = read_hierarchy<DT>(arrays, dim, sweeps, coarse_sweeps, omega,
                                        static_cast<int64_t>(r.element_count()), 0, &h);
  if (error.failure()) return error;
  std::vector<Level<T>>& levels = h.levels;
  Team team(pool);
  for (size_t l = 0; l < levels.size(); ++l) zero_and_find_spans(team, levels[l], l > 0);
  levels[0].r = const_cast<T*>(r.typed_data());  // read only: level 0's r is the input
  const T scale = dim == 2 ? T(1) : T(0.5);  // 2^(2-d)
  v_cycle(team, levels, 0, static_cast<int>(sweeps), static_cast<int>(coarse_sweeps), scale);
  unpad(team, levels[0], levels[0].z, z->typed_data());
  return ffi::Error::Success();
}

// sum_k a[k] b[k] in double precision over 8 interleaved partial sums: one running sum
// would be a chain of dependent additions (a few cycles each) that the compiler may not
// reorder, and at 3D 64^3 the CG's dot products took as long as two smoothing sweeps. The
// order is fixed, so the result is still the same on every run.
template <typename T>
inline double dot_row(const T* __restrict__ a, const T* __restrict__ b, int64_t n) {
  constexpr int kLanes = 8;
  double lane[kLanes] = {};
  int64_t k = 0;
  for (; k + kLanes <= n; k += kLanes) {
    for (int q = 0; q < kLanes; ++q) {
      lane[q] += static_cast<double>(a[k + q]) * static_cast<double>(b[k + q]);
    }
  }
  for (; k < n; ++k) lane[k % kLanes] += static_cast<double>(a[k]) * static_cast<double>(b[k]);
  double sum = 0.0;
  for (int q = 0; q < kLanes; ++q) sum += lane[q];
  return sum;
}

// Conjugate gradients on A x = b preconditioned by the V-cycle, from x = 0: the iteration of
// jaxflip/projection.py's `conjugate_gradient` (the same stopping rule, ||r|| <= tol ||b|| or
// max_iter iterations), with its vector updates and dot products fused into three passes per
// iteration and the dot products summed in double precision. A is the finest level's
// operator on its solved cells and the identity elsewhere.
template <ffi::DataType DT>
ffi::Error mgpcg_call(ffi::ThreadPool pool, ffi::Buffer<DT> b, ffi::RemainingArgs arrays,
                      ffi::Result<ffi::Buffer<DT>> x_out,
                      ffi::Result<ffi::Buffer<ffi::S32>> iterations_out,
                      ffi::Result<ffi::Buffer<DT>> residual_out, int64_t dim, int64_t sweeps,
                      int64_t coarse_sweeps, double omega, double tol, int64_t max_iter) {
  using T = ffi::NativeType<DT>;
  const int64_t cells = static_cast<int64_t>(b.element_count());
  if (static_cast<int64_t>(x_out->element_count()) != cells) {
    return ffi::Error::InvalidArgument("mgpcg: b and x must have the finest level's shape");
  }
  // Scratch beyond the hierarchy: the search direction d (padded like the iterates), A d, r.
  const auto dims = b.dimensions();
  if (static_cast<int64_t>(dims.size()) != dim) {
    return ffi::Error::InvalidArgument("mgpcg: b must be d-dimensional");
  }
  const int64_t padded = (dim == 3 ? dims[0] + 2 : 1) * (dims[dim - 2] + 2) * (dims[dim - 1] + 2);
  Hierarchy<T> h;
  ffi::Error error = read_hierarchy<DT>(arrays, dim, sweeps, coarse_sweeps, omega, cells,
                                        static_cast<size_t>(padded + 2 * cells), &h);
  if (error.failure()) return error;
  std::vector<Level<T>>& levels = h.levels;
  Level<T>& L = levels[0];
  if (L.padded_cells() != padded) return ffi::Error::Internal("mgpcg: padded size");
  T* d = h.extra;  // padded; its halo is zero like the iterates'
  T* ad = d + padded;
  T* r = ad + cells;
  T* x = x_out->typed_data();
  const T* rhs = b.typed_data();
  Team team(pool);
  for (size_t l = 0; l < levels.size(); ++l) {
    zero_and_find_spans(team, levels[l], l > 0, l == 0 ? d : nullptr);  // d = 0 everywhere
  }
  L.r = r;
  const T scale = dim == 2 ? T(1) : T(0.5);
  const int sw = static_cast<int>(sweeps), csw = static_cast<int>(coarse_sweeps);
  const int64_t n1 = L.n[1], n2 = L.n[2];

  // x = 0 and r = b. r is only read on the spans, where b enters; off them A d is 0, so that
  // part of ||r||^2 is a constant.
  std::fill(x, x + cells, T(0));
  const double off_spans = sum_rows(team, L, [&](int64_t i, int64_t j) {
    const int64_t q = i * n1 + j, cell = q * n2;
    return dot_row(rhs + cell, rhs + cell, L.lo[q]) +
           dot_row(rhs + cell + L.hi[q], rhs + cell + L.hi[q], n2 - L.hi[q]);
  });
  const double b_norm2 = off_spans + sum_spans(team, L, [&](int64_t i, int64_t j, int64_t lo,
                                                               int64_t hi) {
    const int64_t cell = (i * n1 + j) * n2;
    for (int64_t k = lo; k < hi; ++k) r[cell + k] = rhs[cell + k];
    return dot_row(rhs + cell + lo, rhs + cell + lo, hi - lo);
  });
  const double threshold = tol * tol * b_norm2;
  // z = M^-1 r lands in the fine level's padded iterate; d = z, rz = r . z.
  auto precondition = [&]() {
    v_cycle(team, levels, 0, sw, csw, scale);
    return sum_spans(team, L, [&](int64_t i, int64_t j, int64_t lo, int64_t hi) {
      const int64_t cell = (i * n1 + j) * n2;
      return dot_row(r + cell + lo, L.z + L.padded_row(i, j) + lo, hi - lo);
    });
  };
  double rz = 0.0, r_norm2 = b_norm2;
  int64_t k = 0;
  if (k < max_iter && r_norm2 > threshold) {
    rz = precondition();
    for_spans(team, L, [&](int64_t i, int64_t j, int64_t lo, int64_t hi) {
      const T* __restrict__ z = L.z + L.padded_row(i, j);
      T* __restrict__ dd = d + L.padded_row(i, j);
      for (int64_t q = lo; q < hi; ++q) dd[q] = z[q];
    });
  }
  while (k < max_iter && r_norm2 > threshold) {
    // A d on the solved cells (0 elsewhere, where d is 0: A is the identity there), d . A d.
    const double d_ad = sum_spans(team, L, [&](int64_t i, int64_t j, int64_t lo, int64_t hi) {
      const int64_t cell = (i * n1 + j) * n2;
      T* __restrict__ row = ad + cell;
      apply_row(L, d, i, j, lo, hi, row);
      for (int64_t q = lo; q < hi; ++q) row[q] = L.diagonal[cell + q] > T(0) ? row[q] : T(0);
      return dot_row(d + L.padded_row(i, j) + lo, row + lo, hi - lo);
    });
    const T alpha = d_ad > 0 ? static_cast<T>(rz / d_ad) : T(0);
    r_norm2 = off_spans + sum_spans(team, L, [&](int64_t i, int64_t j, int64_t lo, int64_t hi) {
      const int64_t cell = (i * n1 + j) * n2;
      const T* __restrict__ dd = d + L.padded_row(i, j);
      T* __restrict__ xx = x + cell;
      T* __restrict__ rr = r + cell;
      const T* __restrict__ aa = ad + cell;
      for (int64_t q = lo; q < hi; ++q) {
        xx[q] += alpha * dd[q];
        rr[q] -= alpha * aa[q];
      }
      return dot_row(rr + lo, rr + lo, hi - lo);  // the row is still in cache
    });
    ++k;
    if (k >= max_iter || r_norm2 <= threshold) break;  // x is final: skip the next direction
    const double rz_new = precondition();
    const T beta = rz > 0 ? static_cast<T>(rz_new / rz) : T(0);
    rz = rz_new;
    for_spans(team, L, [&](int64_t i, int64_t j, int64_t lo, int64_t hi) {
      const T* __restrict__ z = L.z + L.padded_row(i, j);
      T* __restrict__ dd = d + L.padded_row(i, j);
      for (int64_t q = lo; q < hi; ++q) dd[q] = z[q] + beta * dd[q];
    });
  }
  iterations_out->typed_data()[0] = static_cast<int32_t>(k);
  residual_out->typed_data()[0] =
      b_norm2 > 0 ? static_cast<T>(std::sqrt(r_norm2 / b_norm2)) : T(0);
  return ffi::Error::Success();
}

}  // namespace

#define JAXFLIP_VCYCLE_HANDLER(name, DT)                                              \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(name, vcycle_call<DT>,                                \
                                ffi::Ffi::Bind()                                      \
                                    .Ctx<ffi::ThreadPool>()                           \
                                    .Arg<ffi::Buffer<DT>>()                           \
                                    .RemainingArgs()                                  \
                                    .Ret<ffi::Buffer<DT>>()                           \
                                    .Attr<int64_t>("dim")                             \
                                    .Attr<int64_t>("sweeps")                          \
                                    .Attr<int64_t>("coarse_sweeps")                   \
                                    .Attr<double>("omega"));

JAXFLIP_VCYCLE_HANDLER(JaxflipVCycleF32, ffi::F32)
JAXFLIP_VCYCLE_HANDLER(JaxflipVCycleF64, ffi::F64)

#define JAXFLIP_MGPCG_HANDLER(name, DT)                                               \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(name, mgpcg_call<DT>,                                 \
                                ffi::Ffi::Bind()                                      \
                                    .Ctx<ffi::ThreadPool>()                           \
                                    .Arg<ffi::Buffer<DT>>()                           \
                                    .RemainingArgs()                                  \
                                    .Ret<ffi::Buffer<DT>>()                           \
                                    .Ret<ffi::Buffer<ffi::S32>>()                     \
                                    .Ret<ffi::Buffer<DT>>()                           \
                                    .Attr<int64_t>("dim")                             \
                                    .Attr<int64_t>("sweeps")                          \
                                    .Attr<int64_t>("coarse_sweeps")                   \
                                    .Attr<double>("omega")                            \
                                    .Attr<double>("tol")                              \
                                    .Attr<int64_t>("max_iter"));

JAXFLIP_MGPCG_HANDLER(JaxflipMGPCGF32, ffi::F32)
JAXFLIP_MGPCG_HANDLER(JaxflipMGPCGF64, ffi::F64)
