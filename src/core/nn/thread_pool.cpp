#include "insmos/nn/thread_pool.hpp"

#include <algorithm>

namespace insmos {

namespace {
thread_local const ThreadPool* tl_running_pool = nullptr;  // pool whose task this thread runs
thread_local int tl_worker = 0;
}  // namespace

ThreadPool::ThreadPool(int num_threads) {
  if (num_threads < 1) num_threads = static_cast<int>(std::max(1u, std::thread::hardware_concurrency()));
  num_threads_ = num_threads;
  threads_.reserve(num_threads_ - 1);
  for (int w = 1; w < num_threads_; ++w) threads_.emplace_back([this, w] { worker_loop(w); });
}

ThreadPool::~ThreadPool() {
  {
    std::lock_guard<std::mutex> lock(mutex_);
    stop_ = true;
  }
  wake_.notify_all();
  for (auto& t : threads_) t.join();
}

void ThreadPool::run_tasks(int worker) {
  const ThreadPool* outer = tl_running_pool;
  const int outer_worker = tl_worker;
  tl_running_pool = this;
  tl_worker = worker;
  for (;;) {
    if (failed_.load(std::memory_order_relaxed)) break;
    const int64_t task = next_.fetch_add(1, std::memory_order_relaxed);
    if (task >= n_tasks_) break;
    try {
      (*fn_)(task, worker);
    } catch (...) {
      std::lock_guard<std::mutex> lock(mutex_);
      if (!error_) error_ = std::current_exception();
      failed_.store(true, std::memory_order_relaxed);
    }
  }
  tl_running_pool = outer;
  tl_worker = outer_worker;
}

void ThreadPool::worker_loop(int worker) {
  uint64_t seen = 0;
  for (;;) {
    {
      std::unique_lock<std::mutex> lock(mutex_);
      wake_.wait(lock, [&] { return stop_ || generation_ != seen; });
      if (stop_) return;
      seen = generation_;
    }
    run_tasks(worker);
    {
      std::lock_guard<std::mutex> lock(mutex_);
      if (--busy_ == 0) done_.notify_all();
    }
  }
}

void ThreadPool::parallel_for(int64_t n_tasks, const std::function<void(int64_t, int)>& fn) {
  if (n_tasks <= 0) return;
  // Inline: single thread, a single task, or a nested call from one of this pool's tasks.
  if (num_threads_ == 1 || n_tasks == 1 || tl_running_pool == this) {
    const int worker = tl_running_pool == this ? tl_worker : 0;
    for (int64_t t = 0; t < n_tasks; ++t) fn(t, worker);
    return;
  }
  std::lock_guard<std::mutex> call_lock(call_mutex_);
  {
    std::lock_guard<std::mutex> lock(mutex_);
    fn_ = &fn;
    n_tasks_ = n_tasks;
    next_.store(0, std::memory_order_relaxed);
    failed_.store(false, std::memory_order_relaxed);
    error_ = nullptr;
    busy_ = static_cast<int>(threads_.size());
    ++generation_;
  }
  wake_.notify_all();
  run_tasks(0);
  std::exception_ptr error;
  {
    std::unique_lock<std::mutex> lock(mutex_);
    done_.wait(lock, [&] { return busy_ == 0; });
    fn_ = nullptr;
    error = error_;
    error_ = nullptr;
  }
  if (error) std::rethrow_exception(error);
}

void ThreadPool::parallel_ranges(int64_t n, int64_t grain,
                                 const std::function<void(int64_t, int64_t, int)>& fn) {
  if (n <= 0) return;
  grain = std::max<int64_t>(1, grain);
  const int64_t n_tasks = (n + grain - 1) / grain;
  parallel_for(n_tasks, [&](int64_t t, int worker) {
    const int64_t b = t * grain;
    fn(b, std::min(n, b + grain), worker);
  });
}

void parallel_ranges(ThreadPool* pool, int64_t n, int64_t grain,
                     const std::function<void(int64_t, int64_t, int)>& fn) {
  if (n <= 0) return;
  if (pool) {
    pool->parallel_ranges(n, grain, fn);
    return;
  }
  grain = std::max<int64_t>(1, grain);
  for (int64_t b = 0; b < n; b += grain) fn(b, std::min(n, b + grain), 0);
}

}  // namespace insmos
