// A small fixed-size thread pool for the inference kernels (no OpenMP needed).
//
// Determinism contract: parallel_for only decides *which* thread runs a task, never how a task
// computes. Every kernel in insmos splits its work into tasks whose boundaries do not depend on
// the number of threads, so results are bit-identical for 1 and N threads.
#pragma once

#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <exception>
#include <functional>
#include <mutex>
#include <thread>
#include <vector>

namespace insmos {

class ThreadPool {
 public:
  /// `num_threads` counts the calling thread: 1 runs everything inline, N starts N − 1 workers.
  /// Values < 1 mean std::thread::hardware_concurrency().
  explicit ThreadPool(int num_threads = 1);
  ~ThreadPool();
  ThreadPool(const ThreadPool&) = delete;
  ThreadPool& operator=(const ThreadPool&) = delete;

  int size() const { return num_threads_; }

  /// Runs fn(task, worker) for every task in [0, n_tasks) and returns when all are done; `worker`
  /// is in [0, size()) and unique among concurrently running calls (use it to index scratch
  /// buffers). Tasks are claimed dynamically. The first exception thrown by a task is rethrown
  /// here (the remaining tasks are skipped). A call from inside a task runs inline (worker 0 of
  /// the inner loop is the calling task's worker).
  void parallel_for(int64_t n_tasks, const std::function<void(int64_t task, int worker)>& fn);

  /// parallel_for over [0, n) cut into ranges of `grain` (the last one shorter):
  /// fn(begin, end, worker). The cut depends only on n and grain.
  void parallel_ranges(int64_t n, int64_t grain,
                       const std::function<void(int64_t begin, int64_t end, int worker)>& fn);

 private:
  void worker_loop(int worker);
  void run_tasks(int worker);

  int num_threads_ = 1;
  std::vector<std::thread> threads_;
  std::mutex mutex_;
  std::condition_variable wake_;
  std::condition_variable done_;
  std::mutex call_mutex_;  // one parallel_for at a time per pool

  // state of the current call (guarded by mutex_ for the hand-over, atomics for the tasks)
  const std::function<void(int64_t, int)>* fn_ = nullptr;
  int64_t n_tasks_ = 0;
  std::atomic<int64_t> next_{0};
  std::atomic<bool> failed_{false};
  std::exception_ptr error_;
  uint64_t generation_ = 0;
  int busy_ = 0;
  bool stop_ = false;
};

/// Runs fn(begin, end, worker) over [0, n) in ranges of `grain`, on `pool` or inline when it is
/// null.
void parallel_ranges(ThreadPool* pool, int64_t n, int64_t grain,
                     const std::function<void(int64_t begin, int64_t end, int worker)>& fn);

/// Number of threads of `pool`, 1 when it is null.
inline int pool_size(const ThreadPool* pool) { return pool ? pool->size() : 1; }

}  // namespace insmos
