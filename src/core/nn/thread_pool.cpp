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

void ThreadPool::run_tasks(int worker, const Job& job) {
  const ThreadPool* outer = tl_running_pool;
  const int outer_worker = tl_worker;
  tl_running_pool = this;
  tl_worker = worker;
  const uint64_t tag = static_cast<uint64_t>(job.epoch) << 32;
  uint64_t t = ticket_.load(std::memory_order_acquire);
  for (;;) {
    // claim the next task of this job, unless the job is another one or has none left
    if ((t & ~0xffffffffull) != tag || static_cast<uint32_t>(t) >= job.n_tasks) break;
    if (!ticket_.compare_exchange_weak(t, t + 1, std::memory_order_acq_rel, std::memory_order_acquire)) continue;
    const int64_t task = static_cast<uint32_t>(t);
    if (!failed_.load(std::memory_order_relaxed)) {  // after a failure the rest are skipped, still counted
      try {
        (*job.fn)(task, worker);
      } catch (...) {
        std::lock_guard<std::mutex> lock(mutex_);
        if (!error_) error_ = std::current_exception();
        failed_.store(true, std::memory_order_relaxed);
      }
    }
    if (completed_.fetch_add(1, std::memory_order_acq_rel) + 1 == job.n_tasks) {
      std::lock_guard<std::mutex> lock(mutex_);
      done_.notify_all();
    }
    t = ticket_.load(std::memory_order_acquire);
  }
  tl_running_pool = outer;
  tl_worker = outer_worker;
}

void ThreadPool::worker_loop(int worker) {
  uint64_t seen = 0;
  for (;;) {
    Job job;
    {
      std::unique_lock<std::mutex> lock(mutex_);
      wake_.wait(lock, [&] { return stop_ || generation_ != seen; });
      if (stop_) return;
      seen = generation_;
      job = Job{fn_, n_tasks_, static_cast<uint32_t>(generation_)};
    }
    run_tasks(worker, job);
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
  // Tasks are numbered in 32 bits (ticket_): larger calls run as consecutive calls.
  constexpr int64_t kMaxCall = int64_t(1) << 31;
  for (int64_t first = 0; first < n_tasks; first += kMaxCall) {
    const int64_t count = std::min(kMaxCall, n_tasks - first);
    if (first == 0 && count == n_tasks) {
      run_call(static_cast<uint32_t>(count), fn);
    } else {
      const std::function<void(int64_t, int)> shifted = [&](int64_t t, int w) { fn(first + t, w); };
      run_call(static_cast<uint32_t>(count), shifted);
    }
  }
}

void ThreadPool::run_call(uint32_t n_tasks, const std::function<void(int64_t, int)>& fn) {
  std::lock_guard<std::mutex> call_lock(call_mutex_);
  Job job;
  {
    std::lock_guard<std::mutex> lock(mutex_);
    fn_ = &fn;
    n_tasks_ = n_tasks;
    completed_.store(0, std::memory_order_relaxed);
    failed_.store(false, std::memory_order_relaxed);
    error_ = nullptr;
    ++generation_;
    job = Job{fn_, n_tasks_, static_cast<uint32_t>(generation_)};
    ticket_.store(static_cast<uint64_t>(job.epoch) << 32, std::memory_order_release);
  }
  wake_.notify_all();
  run_tasks(0, job);
  std::exception_ptr error;
  {
    std::unique_lock<std::mutex> lock(mutex_);
    done_.wait(lock, [&] { return completed_.load(std::memory_order_acquire) == n_tasks; });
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
