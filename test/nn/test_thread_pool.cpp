// The thread pool (include/insmos/nn/thread_pool.hpp): every task runs exactly once per call
// (also when workers wake late and meet a later call), worker ids are unique among running
// tasks, exceptions reach the caller, nested calls run inline.
#include <gtest/gtest.h>

#include <atomic>
#include <stdexcept>
#include <vector>

#include "insmos/nn/thread_pool.hpp"

namespace insmos {
namespace {

TEST(ThreadPool, EveryTaskRunsOncePerCallAcrossManyCalls) {
  // many short calls back to back: workers that wake late for one call must claim nothing of it
  // nor run a task of the next one twice
  for (int threads : {2, 3, 8}) {
    ThreadPool pool(threads);
    for (int call = 0; call < 2000; ++call) {
      const int64_t n = 1 + call % 7;
      std::vector<std::atomic<int>> runs(static_cast<size_t>(n));
      std::vector<std::atomic<int>> busy(static_cast<size_t>(threads));
      std::atomic<bool> shared_worker{false};
      pool.parallel_for(n, [&](int64_t t, int w) {
        EXPECT_TRUE(w >= 0 && w < threads) << w;
        if (busy[static_cast<size_t>(w)].fetch_add(1) != 0) shared_worker = true;
        runs[static_cast<size_t>(t)].fetch_add(1);
        busy[static_cast<size_t>(w)].fetch_sub(1);
      });
      for (int64_t t = 0; t < n; ++t) ASSERT_EQ(runs[static_cast<size_t>(t)].load(), 1) << "call " << call << " task " << t;
      ASSERT_FALSE(shared_worker) << "two running tasks had the same worker id";
    }
  }
}

TEST(ThreadPool, TheFirstExceptionReachesTheCallerAndThePoolStaysUsable) {
  ThreadPool pool(2);
  EXPECT_THROW(pool.parallel_for(100, [](int64_t t, int) {
    if (t == 3) throw std::runtime_error("task 3");
  }), std::runtime_error);
  std::atomic<int64_t> sum{0};
  pool.parallel_for(100, [&](int64_t t, int) { sum += t; });
  EXPECT_EQ(sum.load(), 4950);
}

TEST(ThreadPool, NestedCallsRunInline) {
  ThreadPool pool(2);
  std::atomic<int> inner{0};
  pool.parallel_for(4, [&](int64_t, int w) {
    pool.parallel_for(3, [&](int64_t, int w2) {
      EXPECT_EQ(w2, w);
      ++inner;
    });
  });
  EXPECT_EQ(inner.load(), 12);
}

}  // namespace
}  // namespace insmos
