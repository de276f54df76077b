// A fixed pool of worker threads owned by a Runtime. run() splits `tasks` task indices among the workers and
// the calling thread (worker 0) with dynamic scheduling, and returns when all are done. One run at a time.
#pragma once
#include <atomic>
#include <condition_variable>
#include <cstddef>
#include <exception>
#include <mutex>
#include <thread>
#include <vector>

namespace nbvh::detail {

class ThreadPool {
 public:
  using TaskFn = void (*)(void* context, std::size_t task, unsigned worker);

  /// `threads` >= 1 workers in total, including the caller of run().
  explicit ThreadPool(unsigned threads);
  ~ThreadPool();
  ThreadPool(const ThreadPool&) = delete;
  ThreadPool& operator=(const ThreadPool&) = delete;

  unsigned size() const { return unsigned(workers_.size()) + 1; }

  /// Runs fn(context, t, worker) for t in [0, tasks). Rethrows the first exception a task threw.
  void run(std::size_t tasks, TaskFn fn, void* context);

  /// Convenience wrapper for a callable f(task, worker) (no allocation: the callable stays on the stack).
  template <class F>
  void for_each(std::size_t tasks, F& f) {
    run(tasks, [](void* c, std::size_t t, unsigned w) { (*static_cast<F*>(c))(t, w); }, &f);
  }

 private:
  void worker_loop(unsigned index);
  void work(unsigned worker);

  std::vector<std::thread> workers_;
  std::mutex mutex_;
  std::condition_variable wake_, done_;
  std::uint64_t generation_ = 0;
  bool stop_ = false;
  unsigned busy_ = 0;
  // The current job.
  TaskFn fn_ = nullptr;
  void* context_ = nullptr;
  std::size_t tasks_ = 0;
  std::atomic<std::size_t> next_{0};
  std::exception_ptr error_;
};

}  // namespace nbvh::detail
