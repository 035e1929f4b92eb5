// Instance detection module (include/insmos/detector.hpp), as training/insmos_train/detector.py
// and box_ops.decode_heads.
#include "insmos/detector.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <numeric>

namespace insmos {

void voxel_cell(const float* xyz, const std::array<float, 3>& lo, float voxel, const Vec4i& grid, int32_t* cell,
                bool* inside) {
  bool in = true;
  for (int d = 0; d < 3; ++d) {
    // torch.floor((xyz.float() - lo) / vs): float32 subtraction, float32 division
    const float f = std::floor((xyz[d] - lo[static_cast<size_t>(d)]) / voxel);
    if (!(f >= 0.0f && f < static_cast<float>(grid[d]))) {
      in = false;
      cell[d] = 0;
    } else {
      cell[d] = static_cast<int32_t>(f);
    }
  }
  *inside = in;
}

DenseTensor to_bev(const SparseTensor& x) {
  const CoordinateSet& s = x.cset();
  if (s.dim != 3 || !s.shape) throw std::invalid_argument("to_bev needs a bounded 3D tensor");
  const Vec4i shape = *s.shape;
  const Vec4i stride = s.stride;
  const int C = x.channels(), Z = shape[2];
  DenseTensor bev(C * Z, shape[1], shape[0]);
  const int64_t n = x.size();
  for (int64_t r = 0; r < n; ++r) {
    const int32_t* c = s.site(r);
    const int cx = c[0] / stride[0], cy = c[1] / stride[1], cz = c[2] / stride[2];
    const float* f = x.feats.data() + r * C;
    for (int ch = 0; ch < C; ++ch) bev.at(ch * Z + cz, cy, cx) = f[ch];
  }
  return bev;
}

Detections decode_heads(const DenseTensor& head, int n_classes, const DetectorConfig& cfg) {
  if (head.channels != n_classes + 8) throw std::invalid_argument("decode_heads: head needs n_classes + 8 channels");
  const int H = head.height, W = head.width;
  const int64_t plane = head.plane();
  const double cell = cfg.bev_cell();
  const double x_min = cfg.point_range[0], y_min = cfg.point_range[1];
  // best logit and label per cell (the first class wins ties), score = sigmoid in float32
  std::vector<float> best_logit(static_cast<size_t>(plane));
  std::vector<int> label(static_cast<size_t>(plane), 0);
  std::vector<float> score(static_cast<size_t>(plane));
  for (int64_t q = 0; q < plane; ++q) {
    float best = head.channel(0)[q];
    int lab = 0;
    for (int c = 1; c < n_classes; ++c) {
      const float v = head.channel(c)[q];
      if (v > best) {
        best = v;
        lab = c;
      }
    }
    best_logit[static_cast<size_t>(q)] = best;
    label[static_cast<size_t>(q)] = lab;
    score[static_cast<size_t>(q)] = 1.0f / (1.0f + std::exp(-best));
  }
  // torch compares the float32 scores with the threshold in float32
  const float threshold = static_cast<float>(cfg.score_threshold);
  std::vector<char> keep(static_cast<size_t>(plane));
  for (int64_t q = 0; q < plane; ++q) keep[static_cast<size_t>(q)] = score[static_cast<size_t>(q)] >= threshold;
  const int peak = cfg.peak_kernel;
  if (peak > 1) {
    // max_pool2d(k, stride 1, padding k // 2) (padding never wins: -inf), separable
    const int r = peak / 2;
    std::vector<float> rows(static_cast<size_t>(plane));
    for (int y = 0; y < H; ++y)
      for (int x = 0; x < W; ++x) {
        float m = -std::numeric_limits<float>::infinity();
        for (int xx = std::max(0, x - r); xx <= std::min(W - 1, x + r); ++xx)
          m = std::max(m, best_logit[static_cast<size_t>(y) * W + xx]);
        rows[static_cast<size_t>(y) * W + x] = m;
      }
    for (int y = 0; y < H; ++y)
      for (int x = 0; x < W; ++x) {
        float m = -std::numeric_limits<float>::infinity();
        for (int yy = std::max(0, y - r); yy <= std::min(H - 1, y + r); ++yy)
          m = std::max(m, rows[static_cast<size_t>(yy) * W + x]);
        const size_t q = static_cast<size_t>(y) * W + x;
        if (!(best_logit[q] >= m)) keep[q] = 0;
      }
  }
  std::vector<int64_t> candidates;
  for (int64_t q = 0; q < plane; ++q)
    if (keep[static_cast<size_t>(q)]) candidates.push_back(q);
  // np.argsort(-scores, kind="stable")[:pre_max] on the float64 scores
  std::stable_sort(candidates.begin(), candidates.end(), [&](int64_t a, int64_t b) {
    return -static_cast<double>(score[static_cast<size_t>(a)]) < -static_cast<double>(score[static_cast<size_t>(b)]);
  });
  if (static_cast<int64_t>(candidates.size()) > cfg.pre_max) candidates.resize(static_cast<size_t>(cfg.pre_max));

  std::vector<BoxParams> boxes;
  std::vector<double> scores;
  std::vector<int> labels;
  boxes.reserve(candidates.size());
  for (int64_t q : candidates) {
    const int64_t row = q / W, col = q % W;
    double c[8];
    for (int k = 0; k < 8; ++k) c[k] = static_cast<double>(head.channel(n_classes + k)[q]);
    boxes.push_back({(static_cast<double>(col) + c[0]) * cell + x_min, (static_cast<double>(row) + c[1]) * cell + y_min,
                     c[2], std::exp(c[3]), std::exp(c[4]), std::exp(c[5]), std::atan2(c[6], c[7])});
    scores.push_back(static_cast<double>(score[static_cast<size_t>(q)]));
    labels.push_back(label[static_cast<size_t>(q)]);
  }
  const std::vector<int64_t> kept = nms_bev(boxes, scores, cfg.nms_iou, cfg.post_max);
  Detections out;
  for (int64_t k : kept) {
    out.boxes.push_back(boxes[static_cast<size_t>(k)]);
    out.scores.push_back(scores[static_cast<size_t>(k)]);
    out.labels.push_back(labels[static_cast<size_t>(k)]);
  }
  return out;
}

// ---------------------------------------------------------------- the module
Detector::Detector(const Model& model) : cfg_(model.config().detector) {
  if (!cfg_.enabled) throw ModelError("model " + model.path() + ": the detector is disabled in its config");
  const double eps = model.bn_eps().detector;
  k3_ = Kernel::cube(3, 3);
  conv_out_kernel_ = Kernel::make(3, Vec4i{1, 1, 3, 1}, Vec4i{0, 0, 0, 0});
  const std::string e = "detector.encoder.";
  conv_input_ = pad_conv(model.sparse_conv_bn(e + "conv_input", eps));
  conv1_ = pad_conv(model.sparse_conv_bn(e + "conv1", eps));
  for (size_t s = 0; s < 3; ++s) {
    const std::string p = e + "conv" + std::to_string(s + 2);
    stages_[s][0] = pad_conv(model.sparse_conv_bn(p + ".down", eps));
    stages_[s][1] = pad_conv(model.sparse_conv_bn(p + ".subm1", eps));
    stages_[s][2] = pad_conv(model.sparse_conv_bn(p + ".subm2", eps));
  }
  conv_out_ = pad_conv(model.sparse_conv_bn(e + "conv_out", eps));
  for (int i = 0; i <= cfg_.bev_layers; ++i) {
    const std::string p = "detector.backbone.convs." + std::to_string(i);
    bev_convs_.push_back(model.conv2d(p + ".0", false, p + ".1", eps));
  }
  bev_up_ = model.conv_transpose2d_bn("detector.backbone.up.0", "detector.backbone.up.1", eps);
  // The two 1×1 head convs read the same input: one conv with both outputs.
  const Tensor& hw = model.tensor("detector.head.heatmap.weight");
  const Tensor& bw = model.tensor("detector.head.box.weight");
  std::vector<float> w(hw.data), b(model.tensor("detector.head.heatmap.bias").data);
  w.insert(w.end(), bw.data.begin(), bw.data.end());
  const auto& bb = model.tensor("detector.head.box.bias").data;
  b.insert(b.end(), bb.begin(), bb.end());
  head_ = Conv2dWeight(cfg_.n_classes() + 8, cfg_.up_width, 1, 1, std::move(w), std::move(b));
}

DetectorInput Detector::voxelize(CoordinateManager& m, const PointsXYZI& points, const Logits& motion_logits,
                                 ThreadPool* pool) const {
  const int64_t n = points.rows();
  if (motion_logits.rows() != n) throw std::invalid_argument("Detector::voxelize: one row of logits per point");
  const std::array<float, 3> lo{static_cast<float>(cfg_.point_range[0]), static_cast<float>(cfg_.point_range[1]),
                                static_cast<float>(cfg_.point_range[2])};
  const float vs = static_cast<float>(cfg_.voxel_size);
  const Vec4i grid = cfg_.grid_shape();
  std::vector<int32_t> cells(static_cast<size_t>(3 * n));
  std::vector<char> inside(static_cast<size_t>(n));
  parallel_ranges(pool, n, 16384, [&](int64_t begin, int64_t end, int) {
    for (int64_t i = begin; i < end; ++i) {
      bool in = false;
      voxel_cell(points.row(i).data(), lo, vs, grid, cells.data() + 3 * i, &in);
      inside[static_cast<size_t>(i)] = in;
    }
  });
  std::vector<int32_t> coords;
  std::vector<int64_t> rows;
  coords.reserve(static_cast<size_t>(3 * n));
  for (int64_t i = 0; i < n; ++i)
    if (inside[static_cast<size_t>(i)]) {
      rows.push_back(i);
      coords.insert(coords.end(), cells.begin() + 3 * i, cells.begin() + 3 * i + 3);
    }
  Voxelization v = insmos::voxelize(coords, 3);
  DetectorInput out;
  out.point_voxel.assign(static_cast<size_t>(n), -1);
  for (size_t k = 0; k < rows.size(); ++k) out.point_voxel[static_cast<size_t>(rows[k])] = v.point_to_site[k];
  FeatureMatrix points7(n, kDetectorPointFeatures);
  points7.leftCols<4>() = points;
  points7.rightCols<3>() = motion_logits;
  FeatureMatrix feats = mean_of_first(points7, out.point_voxel, v.num_sites(), cfg_.max_points_per_voxel);
  out.x = SparseTensor::from_coords(m, 3, std::move(v.sites), std::move(feats), Vec4i{1, 1, 1, 1}, grid);
  return out;
}

DetectorOutput Detector::forward(const SparseTensor& x, NetworkTrace* trace, StageMarks* marks) const {
  const Epilogue relu{true, nullptr};
  const Vec4i s2{2, 2, 2, 1};
  DetectorOutput out;
  out.levels.reserve(5);
  auto mark = [&](const std::string& name) {
    if (marks) marks->mark(name);
  };
  {
    // The encoder's sets and kernel maps first, so that the stage times show them apart from
    // the convolutions (the layers below find them in the manager's cache; the fusion module
    // reuses the same maps).
    CoordinateManager& m = *x.manager;
    int id = x.set_id;
    m.submanifold_map(id, k3_);
    for (size_t s = 0; s < 3; ++s) {
      id = m.strided_set(id, k3_, s2);
      m.submanifold_map(id, k3_);
    }
    m.strided_set(id, conv_out_kernel_, Vec4i{1, 1, 2, 1});
  }
  mark("detector.encoder.maps");
  SparseTensor y = subm_conv(x, k3_, conv_input_, relu);
  if (trace) trace->add_sparse("detector.encoder.conv_input", y);
  y = subm_conv(y, k3_, conv1_, relu);
  if (trace) trace->add_sparse("detector.encoder.conv1", y);
  out.levels.push_back(std::move(y));
  for (size_t s = 0; s < 3; ++s) {
    y = strided_conv(out.levels.back(), k3_, s2, stages_[s][0], relu);
    y = subm_conv(y, k3_, stages_[s][1], relu);
    y = subm_conv(y, k3_, stages_[s][2], relu);
    if (trace) trace->add_sparse("detector.encoder.conv" + std::to_string(s + 2), y);
    out.levels.push_back(std::move(y));
  }
  y = strided_conv(out.levels.back(), conv_out_kernel_, Vec4i{1, 1, 2, 1}, conv_out_, relu);
  if (trace) trace->add_sparse("detector.encoder.conv_out", y);
  out.levels.push_back(std::move(y));
  mark("detector.encoder");

  out.bev = to_bev(out.levels.back());
  if (trace) trace->add_dense("detector.bev", out.bev);
  mark("detector.bev");

  ThreadPool* pool = x.manager->pool();
  DenseTensor a = conv2d(out.bev, bev_convs_[0], 1, true, pool), b;
  for (size_t i = 1; i < bev_convs_.size(); ++i) {
    conv2d(a, bev_convs_[i], 1, true, b, pool);
    std::swap(a, b);
  }
  DenseTensor features = conv_transpose2d(a, bev_up_, true, pool);
  if (trace) trace->add_dense("detector.backbone", features);
  mark("detector.backbone");

  out.head = conv2d(features, head_, 0, false, pool);
  if (trace) {
    trace->add_dense("detector.head.0", out.head, 0, cfg_.n_classes());
    trace->add_dense("detector.head.1", out.head, cfg_.n_classes(), 8);
  }
  mark("detector.head");

  out.detections = decode_heads(out.head, cfg_.n_classes(), cfg_);
  mark("detector.decode");
  return out;
}

}  // namespace insmos
