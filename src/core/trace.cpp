#include "insmos/trace.hpp"

#include <chrono>
#include <ctime>

namespace insmos {

namespace {

double wall_ms() {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now().time_since_epoch()).count();
}

}  // namespace

double process_cpu_ms() {
  timespec ts{};
  clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &ts);
  return 1e3 * static_cast<double>(ts.tv_sec) + 1e-6 * static_cast<double>(ts.tv_nsec);
}

// ---------------------------------------------------------------- stage marks
StageMarks::StageMarks(StageTimes* wall, StageTimes* cpu)
    : wall_(wall), cpu_(cpu), last_wall_(wall_ms()), last_cpu_(cpu ? process_cpu_ms() : 0) {}

void StageMarks::mark(const std::string& name) {
  const double w = wall_ms();
  if (wall_) wall_->emplace_back(name, w - last_wall_);
  last_wall_ = w;
  if (cpu_) {
    const double c = process_cpu_ms();
    cpu_->emplace_back(name, c - last_cpu_);
    last_cpu_ = c;
  }
}

// ---------------------------------------------------------------- the trace
void NetworkTrace::add_sparse(const std::string& name, const SparseTensor& x) {
  const CoordinateSet& s = x.cset();
  add_ints(name + ".coords", s.coords, {s.size(), s.dim});
  add_matrix(name + ".feats", x.feats.data(), x.feats.rows(), x.feats.cols());
}

void NetworkTrace::add_matrix(const std::string& name, const float* data, int64_t rows, int64_t cols) {
  TraceTensor t;
  t.shape = {rows, cols};
  t.floats.assign(data, data + rows * cols);
  tensors[name] = std::move(t);
}

void NetworkTrace::add_dense(const std::string& name, const DenseTensor& x, int first_channel, int channels) {
  if (channels < 0) channels = x.channels - first_channel;
  TraceTensor t;
  t.shape = {channels, x.height, x.width};
  t.floats.assign(x.channel(first_channel), x.channel(first_channel) + channels * x.plane());
  tensors[name] = std::move(t);
}

void NetworkTrace::add_ints(const std::string& name, std::vector<int32_t> values, std::vector<int64_t> shape) {
  TraceTensor t;
  t.shape = std::move(shape);
  t.ints = std::move(values);
  t.is_int = true;
  tensors[name] = std::move(t);
}

}  // namespace insmos
