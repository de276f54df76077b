// client/native/common/parallel_for.hpp: nbvh::parallel_for and nbvh::ThreadPool, shared with the Python
// extension modules.
#include <gtest/gtest.h>

#include <atomic>
#include <chrono>
#include <mutex>
#include <set>
#include <stdexcept>
#include <thread>
#include <vector>

#include "common/parallel_for.hpp"

namespace nbvh::test {
namespace {

struct Seen {
  std::vector<std::atomic<int>> count;
  std::mutex mutex;
  std::set<std::pair<std::size_t, std::size_t>> ranges;
  std::set<unsigned> workers;
  explicit Seen(std::size_t n) : count(n) {}
  void add(std::size_t begin, std::size_t end, unsigned worker) {
    for (std::size_t i = begin; i < end; ++i) count[i]++;
    std::lock_guard<std::mutex> lock(mutex);
    ranges.insert({begin, end});
    workers.insert(worker);
  }
  bool each_once() const {
    for (const auto& c : count)
      if (c.load() != 1) return false;
    return true;
  }
};

TEST(ParallelFor, ResolvesThreadCounts) {
  EXPECT_EQ(resolve_threads(3), 3u);
  EXPECT_EQ(resolve_threads(0), hardware_threads());
  EXPECT_EQ(resolve_threads(-2), hardware_threads());
  EXPECT_GE(hardware_threads(), 1u);
}

TEST(ParallelFor, CoversEveryIndexOnceInChunks) {
  for (std::size_t n : {std::size_t(1), std::size_t(7), std::size_t(1000), std::size_t(1001)}) {
    for (int threads : {1, 2, 3, 8}) {
      for (std::size_t chunk : {std::size_t(0), std::size_t(1), std::size_t(16), std::size_t(5000)}) {
        Seen seen(n);
        parallel_for(n, threads, [&](std::size_t b, std::size_t e, unsigned w) { seen.add(b, e, w); }, chunk);
        EXPECT_TRUE(seen.each_once()) << n << " " << threads << " " << chunk;
        const std::size_t c = chunk ? chunk : (n + threads - 1) / threads;
        EXPECT_EQ(seen.ranges.size(), (n + c - 1) / c);
        for (const auto& r : seen.ranges) {
          EXPECT_EQ(r.first % c, 0u);
          EXPECT_EQ(r.second, std::min(n, r.first + c));
        }
        for (unsigned w : seen.workers) EXPECT_LT(w, unsigned(threads));
      }
    }
  }
}

TEST(ParallelFor, OneThreadRunsOnTheCallerInOrder) {
  const std::thread::id caller = std::this_thread::get_id();
  std::vector<std::size_t> begins;
  auto record = [&](std::size_t b, std::size_t) {
    EXPECT_EQ(std::this_thread::get_id(), caller);
    begins.push_back(b);
  };
  parallel_for(10, 1, record, 3);
  EXPECT_EQ(begins, (std::vector<std::size_t>{0, 3, 6, 9}));
  parallel_for(0, 4, [&](std::size_t, std::size_t) { ADD_FAILURE() << "called for n = 0"; });
}

TEST(ParallelFor, UsesSeveralThreads) {
  // Every range waits until two distinct threads have arrived, so this only finishes with real parallelism.
  std::mutex mutex;
  std::set<std::thread::id> ids;
  std::atomic<int> arrived{0};
  auto meet = [&](std::size_t, std::size_t) {
    {
      std::lock_guard<std::mutex> lock(mutex);
      ids.insert(std::this_thread::get_id());
    }
    arrived++;
    const auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(10);
    while (arrived.load() < 2 && std::chrono::steady_clock::now() < deadline) std::this_thread::yield();
  };
  parallel_for(2, 2, meet, 1);
  EXPECT_EQ(ids.size(), 2u);
}

TEST(ParallelFor, PropagatesTheFirstExceptionAndStops) {
  std::atomic<int> calls{0};
  auto first_fails = [&](std::size_t b, std::size_t) {
    calls++;
    if (b == 0) throw std::runtime_error("range 0");
    std::this_thread::sleep_for(std::chrono::milliseconds(1));
  };
  EXPECT_THROW(parallel_for(1000, 4, first_fails, 1), std::runtime_error);
  EXPECT_LT(calls.load(), 500);  // the hand-out stopped (range 0 is the first one handed out)
  auto fifth_fails = [](std::size_t b, std::size_t) {
    if (b == 4) throw std::invalid_argument("four");
  };
  try {
    parallel_for(8, 1, fifth_fails, 1);
    FAIL();
  } catch (const std::invalid_argument& e) {
    EXPECT_STREQ(e.what(), "four");
  }
}

TEST(ThreadPool, SameContractAsParallelFor) {
  ThreadPool pool(3);
  EXPECT_EQ(pool.size(), 3u);
  for (int round = 0; round < 50; ++round) {
    const std::size_t n = 1 + std::size_t(round) * 37;
    Seen seen(n);
    pool.parallel_for(n, [&](std::size_t b, std::size_t e, unsigned w) { seen.add(b, e, w); }, round % 4 ? 8 : 0);
    EXPECT_TRUE(seen.each_once());
    for (unsigned w : seen.workers) EXPECT_LT(w, pool.size());
  }
  EXPECT_EQ(ThreadPool(0).size(), hardware_threads());
  EXPECT_EQ(ThreadPool(1).size(), 1u);
}

TEST(ThreadPool, PropagatesExceptionsAndStaysUsable) {
  ThreadPool pool(2);
  auto fails = [](std::size_t b, std::size_t) {
    if (b == 50) throw std::runtime_error("fifty");
  };
  EXPECT_THROW(pool.parallel_for(100, fails, 1), std::runtime_error);
  std::atomic<std::size_t> sum{0};
  auto add = [&](std::size_t b, std::size_t e) {
    for (std::size_t i = b; i < e; ++i) sum += i;
  };
  pool.parallel_for(100, add, 7);
  EXPECT_EQ(sum.load(), 4950u);
}

TEST(ThreadPool, SerialisesConcurrentCallers) {
  ThreadPool pool(2);
  std::atomic<int> inside{0}, most{0};
  auto body = [&](std::size_t, std::size_t) {
    const int now = ++inside;
    int seen = most.load();
    while (now > seen && !most.compare_exchange_weak(seen, now)) {
    }
    std::this_thread::yield();
    --inside;
  };
  std::thread other([&] {
    for (int i = 0; i < 200; ++i) pool.parallel_for(4, body, 1);
  });
  for (int i = 0; i < 200; ++i) pool.parallel_for(4, body, 1);
  other.join();
  EXPECT_LE(most.load(), 2);  // never more than the pool's two workers at once
}

}  // namespace
}  // namespace nbvh::test
