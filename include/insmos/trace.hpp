// What a forward pass can record besides its answer: the time of each stage (StageMarks) and
// named intermediate tensors for the parity tests (NetworkTrace). Used by the network's stages
// (motion_net, detector, fusion) and by network.hpp. ROS-free.
#pragma once

#include <cstdint>
#include <map>
#include <string>
#include <utility>
#include <vector>

#include "insmos/nn/dense_conv.hpp"     // DenseTensor
#include "insmos/nn/sparse_tensor.hpp"  // SparseTensor

namespace insmos {

/// CPU time of the process (every thread), milliseconds since an arbitrary start.
double process_cpu_ms();

/// Milliseconds per stage, in run order; the entries are disjoint (they add up to the pass).
using StageTimes = std::vector<std::pair<std::string, double>>;

/// Stage boundaries: mark(name) appends the wall time (steady clock) and the process CPU time
/// (all threads) since the previous mark (or the construction) to the lists given (either may
/// be null).
class StageMarks {
 public:
  StageMarks(StageTimes* wall, StageTimes* cpu);
  void mark(const std::string& name);
  bool active() const { return wall_ || cpu_; }

 private:
  StageTimes *wall_, *cpu_;
  double last_wall_ = 0, last_cpu_ = 0;
};

/// Optional record of named intermediate tensors of one forward pass, for the parity tests. The
/// names are those of training/insmos_train/export.py's fixtures: a sparse module output NAME is
/// NAME.coords (int, rows × D, finest-grid units) + NAME.feats (rows × C); dense ones (C, H, W).
struct TraceTensor {
  std::vector<int64_t> shape;
  std::vector<float> floats;   // for float tensors
  std::vector<int32_t> ints;   // for integer tensors
  bool is_int = false;
};

struct NetworkTrace {
  std::map<std::string, TraceTensor> tensors;

  void add_sparse(const std::string& name, const SparseTensor& x);
  void add_matrix(const std::string& name, const float* data, int64_t rows, int64_t cols);
  void add_dense(const std::string& name, const DenseTensor& x, int first_channel = 0, int channels = -1);
  void add_ints(const std::string& name, std::vector<int32_t> values, std::vector<int64_t> shape);
};

}  // namespace insmos
