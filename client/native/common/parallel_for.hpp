// The one way native nbvh code fans work out over threads: used by the C++ runtime SDK (client/runtime) and by the
// Python extension modules (worker/engine/native, worker/bvh/native). Header-only, C++17, standard library only.
// Not part of the SDK's installed interface (docs/runtime.md, "Threading").
//
//   nbvh::parallel_for(n, threads, fn[, chunk])   starts threads for one call and joins them before returning
//   nbvh::ThreadPool pool(threads);                keeps its threads for repeated calls (a Runtime's queries):
//   pool.parallel_for(n, fn[, chunk])              the same call on the pool's threads
//
// Both split [0, n) into consecutive ranges of `chunk` indices (the last one shorter; chunk 0 = one range per
// thread, ceil(n / threads) indices each) and call fn(begin, end, worker) -- or fn(begin, end) -- once per range.
// Ranges are handed out dynamically, in index order, to the calling thread (always worker 0) and at most
// threads - 1 others; `worker` (0 .. threads-1) identifies the thread, so per-thread scratch can be indexed by it.
// Which worker gets which range is not deterministic: results must not depend on it. A thread count of 0 (or
// less) means std::thread::hardware_concurrency(); with one thread, or one range, fn runs on the caller alone.
//
// Exceptions: the first exception thrown by fn stops the hand-out of further ranges; ranges already running
// finish, every thread is joined (or parked, for the pool), and the exception is rethrown to the caller. If a
// thread cannot be started the call runs on the threads it has (the caller at least); ThreadPool's constructor
// instead throws, after joining the threads it had started.
#pragma once

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <cstddef>
#include <cstdint>
#include <exception>
#include <memory>
#include <mutex>
#include <thread>
#include <type_traits>
#include <vector>

namespace nbvh {

/// std::thread::hardware_concurrency(), at least 1.
inline unsigned hardware_threads() { return std::max(1u, std::thread::hardware_concurrency()); }

/// The thread count a request stands for: `requested` when positive (at most 2^20), else hardware_threads().
inline unsigned resolve_threads(long long requested) {
  return requested > 0 ? unsigned(std::min<long long>(requested, 1 << 20)) : hardware_threads();
}

namespace parallel_detail {

// The end of the range that starts at `begin` (< n), without overflowing.
inline std::size_t range_end(std::size_t begin, std::size_t chunk, std::size_t n) {
  return chunk < n - begin ? begin + chunk : n;
}

// One call's ranges: handed out by an atomic counter, the first exception kept. Lives on the caller's stack.
class Job {
 public:
  using Body = void (*)(void* fn, std::size_t begin, std::size_t end, unsigned worker);

  Job(std::size_t n, std::size_t chunk, Body body, void* fn)
      : n_(n), chunk_(chunk), ranges_(n / chunk + (n % chunk != 0)), body_(body), fn_(fn) {}

  /// Runs ranges until none is left (or one failed).
  void work(unsigned worker) noexcept {
    for (;;) {
      const std::size_t r = next_.fetch_add(1, std::memory_order_relaxed);
      if (r >= ranges_) return;
      const std::size_t begin = r * chunk_;
      try {
        body_(fn_, begin, range_end(begin, chunk_, n_), worker);
      } catch (...) {
        std::lock_guard<std::mutex> lock(error_mutex_);
        if (!error_) error_ = std::current_exception();
        next_.store(ranges_, std::memory_order_relaxed);  // stop handing out ranges
      }
    }
  }

  /// After every worker has returned from work(): rethrows the first exception, if any.
  void rethrow() const {
    if (error_) std::rethrow_exception(error_);
  }

 private:
  const std::size_t n_, chunk_, ranges_;
  const Body body_;
  void* const fn_;
  std::atomic<std::size_t> next_{0};
  std::mutex error_mutex_;
  std::exception_ptr error_;
};

template <class F>
void call(F& fn, std::size_t begin, std::size_t end, unsigned worker) {
  if constexpr (std::is_invocable_v<F&, std::size_t, std::size_t, unsigned>) {
    fn(begin, end, worker);
  } else {
    static_assert(std::is_invocable_v<F&, std::size_t, std::size_t>,
                  "parallel_for: fn must be callable as fn(begin, end, worker) or fn(begin, end)");
    (void)worker;
    fn(begin, end);
  }
}

template <class F>
void call_erased(void* fn, std::size_t begin, std::size_t end, unsigned worker) {
  call(*static_cast<F*>(fn), begin, end, worker);
}

// Runs every range on the calling thread (worker 0), in order.
template <class F>
void call_all(F& fn, std::size_t n, std::size_t chunk) {
  for (std::size_t begin = 0; begin < n;) {
    const std::size_t end = range_end(begin, chunk, n);
    call(fn, begin, end, 0);
    begin = end;
  }
}

template <class F>
void* erase(F& fn) {
  return const_cast<void*>(static_cast<const void*>(std::addressof(fn)));
}

inline std::size_t default_chunk(std::size_t n, unsigned threads) { return n / threads + (n % threads != 0); }

// Threads started for one parallel_for call, joined when it goes out of scope (also while unwinding).
class ThreadGroup {
 public:
  ThreadGroup() = default;
  ThreadGroup(const ThreadGroup&) = delete;
  ThreadGroup& operator=(const ThreadGroup&) = delete;
  ~ThreadGroup() {
    for (std::thread& t : threads_) t.join();
  }

  /// Starts `count` threads running job.work(1..count); stops early, without throwing, if one cannot start.
  void start(Job& job, unsigned count) noexcept {
    try {
      threads_.reserve(count);
      for (unsigned w = 1; w <= count; ++w) threads_.emplace_back([&job, w] { job.work(w); });
    } catch (...) {
      // Fewer threads: the ones running (and the caller) take up the remaining ranges.
    }
  }

 private:
  std::vector<std::thread> threads_;
};

}  // namespace parallel_detail

/// Calls fn(begin, end[, worker]) for consecutive ranges of `chunk` indices covering [0, n), on `threads` threads
/// (the caller included; 0 = hardware threads) started for this call. See the top of this file.
template <class Fn>
void parallel_for(std::size_t n, long long threads, Fn&& fn, std::size_t chunk = 0) {
  using F = std::remove_reference_t<Fn>;
  if (n == 0) return;
  const unsigned count = resolve_threads(threads);
  if (chunk == 0) chunk = parallel_detail::default_chunk(n, count);
  const std::size_t ranges = n / chunk + (n % chunk != 0);
  const unsigned workers = unsigned(std::min<std::size_t>(count, ranges));
  if (workers <= 1) {
    parallel_detail::call_all(fn, n, chunk);
    return;
  }
  parallel_detail::Job job(n, chunk, &parallel_detail::call_erased<F>, parallel_detail::erase(fn));
  {
    parallel_detail::ThreadGroup group;
    group.start(job, workers - 1);
    job.work(0);
  }
  job.rethrow();
}

/// A fixed set of threads for repeated parallel_for calls. `threads` workers in total (0 = hardware threads), the
/// caller of parallel_for being worker 0, so a pool of 1 starts no thread. Calls from several threads are
/// serialised; a call from inside fn (on the same pool) would deadlock. Calls allocate nothing.
class ThreadPool {
 public:
  explicit ThreadPool(long long threads = 0) {
    const unsigned count = resolve_threads(threads);
    workers_.reserve(count - 1);
    try {
      for (unsigned i = 1; i < count; ++i) workers_.emplace_back([this, i] { worker_loop(i); });
    } catch (...) {
      stop();
      throw;
    }
  }
  ~ThreadPool() { stop(); }
  ThreadPool(const ThreadPool&) = delete;
  ThreadPool& operator=(const ThreadPool&) = delete;

  /// Workers in total, the caller of parallel_for included.
  unsigned size() const { return unsigned(workers_.size()) + 1; }

  /// nbvh::parallel_for(n, size(), fn, chunk) on the pool's threads.
  template <class Fn>
  void parallel_for(std::size_t n, Fn&& fn, std::size_t chunk = 0) {
    using F = std::remove_reference_t<Fn>;
    if (n == 0) return;
    if (chunk == 0) chunk = parallel_detail::default_chunk(n, size());
    if (workers_.empty() || chunk >= n) {
      parallel_detail::call_all(fn, n, chunk);
      return;
    }
    parallel_detail::Job job(n, chunk, &parallel_detail::call_erased<F>, parallel_detail::erase(fn));
    run(job);
    job.rethrow();
  }

 private:
  void run(parallel_detail::Job& job) {
    std::lock_guard<std::mutex> serial(run_mutex_);
    {
      std::lock_guard<std::mutex> lock(mutex_);
      job_ = &job;
      busy_ = unsigned(workers_.size());
      ++generation_;
    }
    wake_.notify_all();
    job.work(0);
    std::unique_lock<std::mutex> lock(mutex_);
    done_.wait(lock, [&] { return busy_ == 0; });
    job_ = nullptr;
  }

  void worker_loop(unsigned index) {
    std::uint64_t seen = 0;
    for (;;) {
      parallel_detail::Job* job;
      {
        std::unique_lock<std::mutex> lock(mutex_);
        wake_.wait(lock, [&] { return stop_ || generation_ != seen; });
        if (stop_) return;
        seen = generation_;
        job = job_;
      }
      job->work(index);
      std::lock_guard<std::mutex> lock(mutex_);
      if (--busy_ == 0) done_.notify_all();
    }
  }

  void stop() noexcept {
    {
      std::lock_guard<std::mutex> lock(mutex_);
      stop_ = true;
    }
    wake_.notify_all();
    for (std::thread& t : workers_) t.join();
  }

  std::vector<std::thread> workers_;
  std::mutex run_mutex_;  // one parallel_for at a time
  std::mutex mutex_;      // guards the fields below
  std::condition_variable wake_, done_;
  std::uint64_t generation_ = 0;
  bool stop_ = false;
  unsigned busy_ = 0;
  parallel_detail::Job* job_ = nullptr;
};

}  // namespace nbvh
