// The model loader (include/insmos/model.hpp): a tiny valid model written here from C++, then
// every way a file can be broken, each with its clear error. Also a smoke run of the network on
// that model (results independent of the thread count).
#include <gtest/gtest.h>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <random>
#include <string>

#include <unistd.h>

#include <nlohmann/json.hpp>

#include "insmos/model.hpp"
#include "insmos/network.hpp"
#include "insmos/nn/thread_pool.hpp"
#include "tiny_model.hpp"

namespace insmos {
namespace {

namespace fs = std::filesystem;
using json = nlohmann::json;
using test::TinyModel;
using test::tiny_config;

class ModelLoader : public test::ModelFileTest {};

TEST_F(ModelLoader, LoadsAValidModelAndFillsTheInfo) {
  TinyModel t;
  const std::string path = t.write(dir_);
  const Model m(path);
  EXPECT_EQ(m.info().name, "unit");
  EXPECT_EQ(m.info().path, path);
  EXPECT_EQ(m.info().window.n_scans, 3);
  EXPECT_DOUBLE_EQ(m.info().window.delta_t, 0.1);
  EXPECT_DOUBLE_EQ(m.info().window.max_range, 50.0);
  EXPECT_EQ(m.info().class_names, (std::vector<std::string>{"Car", "Pedestrian", "Cyclist"}));
  EXPECT_DOUBLE_EQ(m.info().refinement.match_size, 0.25);
  EXPECT_EQ(m.info().refinement.theta0, 5);
  EXPECT_EQ(m.config().detector.grid_shape(), (Vec4i{400, 400, 40, 1}));
  EXPECT_EQ(m.config().detector.bev_height(), 2);
  EXPECT_EQ(m.tensors().size(), t.shapes.size());
  EXPECT_EQ(m.tensor("motion_net.stem.conv.weight").shape, (std::vector<int64_t>{27, 1, 2}));
  EXPECT_DOUBLE_EQ(m.bn_eps().detector, 1e-3);
}

TEST_F(ModelLoader, FoldsBatchNormWithTheModulesEps) {
  TinyModel t;
  const Model m(t.write(dir_));
  const ConvWeight w = m.sparse_conv_bn("motion_net.stem", 1e-5);
  const auto& raw = t.values.at("motion_net.stem.conv.weight");
  const auto& g = t.values.at("motion_net.stem.bn.weight");
  const auto& b = t.values.at("motion_net.stem.bn.bias");
  const auto& mu = t.values.at("motion_net.stem.bn.running_mean");
  const auto& var = t.values.at("motion_net.stem.bn.running_var");
  for (int c = 0; c < 2; ++c) {
    const float s = g[c] / std::sqrt(var[c] + 1e-5f);
    EXPECT_FLOAT_EQ(w.weight[static_cast<size_t>(5 * 2 + c)], raw[static_cast<size_t>(5 * 2 + c)] * s);
    EXPECT_FLOAT_EQ(w.bias[static_cast<size_t>(c)], b[c] - mu[c] * s);
  }
  // a linear layer is [c_out, c_in] in PyTorch, [1, c_in, c_out] here
  const ConvWeight l = m.sparse_linear("motion_net.out");
  EXPECT_EQ(l.c_in, 2);
  EXPECT_EQ(l.c_out, 3);
  EXPECT_FLOAT_EQ(l.weight[1 * 3 + 2], t.values.at("motion_net.out.linear.weight")[2 * 2 + 1]);
}

TEST_F(ModelLoader, MissingJson) {
  const std::string msg = error_of((dir_ / "nope.json").string());
  EXPECT_ERROR_HAS(msg, "nope.json");
  EXPECT_ERROR_HAS(msg, "does not exist");
}

TEST_F(ModelLoader, MissingSafetensors) {
  TinyModel t;
  const std::string path = t.write(dir_);
  fs::remove(dir_ / "unit.safetensors");
  const std::string msg = error_of(path);
  EXPECT_ERROR_HAS(msg, "unit.safetensors");
  EXPECT_ERROR_HAS(msg, "does not exist");
}

TEST_F(ModelLoader, TruncatedSafetensors) {
  TinyModel t;
  const std::string path = t.write(dir_);
  const fs::path st = dir_ / "unit.safetensors";
  const auto size = fs::file_size(st);
  fs::resize_file(st, size - 10);  // the last tensor's data is cut
  std::string msg = error_of(path);
  EXPECT_ERROR_HAS(msg, "truncated");
  EXPECT_ERROR_HAS(msg, "tensor '");
  fs::resize_file(st, 100);  // inside the header
  msg = error_of(path);
  EXPECT_ERROR_HAS(msg, "header claims");
  fs::resize_file(st, 5);  // not even the length
  msg = error_of(path);
  EXPECT_ERROR_HAS(msg, "shorter than the 8-byte header length");
}

TEST_F(ModelLoader, WrongVersionAndFormat) {
  TinyModel t;
  t.header["version"] = 2;
  std::string msg = error_of(t.write(dir_));
  EXPECT_ERROR_HAS(msg, "version");
  EXPECT_ERROR_HAS(msg, "reads version 1");
  t.header["version"] = 1;
  t.header["format"] = "something-else";
  msg = error_of(t.write(dir_));
  EXPECT_ERROR_HAS(msg, "format");
  EXPECT_ERROR_HAS(msg, "something-else");
}

TEST_F(ModelLoader, MissingTensor) {
  TinyModel t;
  t.values.erase("fusion.fuse4.bn.running_var");
  const std::string msg = error_of(t.write(dir_));
  EXPECT_ERROR_HAS(msg, "'fusion.fuse4.bn.running_var' is missing");
  // missing from the manifest of the .json
  TinyModel u;
  u.header["tensors"].erase("detector.head.box.bias");
  const std::string msg2 = error_of(u.write(dir_));
  EXPECT_ERROR_HAS(msg2, "tensors: no entry 'detector.head.box.bias'");
}

TEST_F(ModelLoader, WrongShape) {
  TinyModel t;
  t.shapes["motion_net.down.1.block.conv1.conv.weight"] = {81, 2, 5};
  t.values["motion_net.down.1.block.conv1.conv.weight"].resize(81 * 2 * 5);
  const std::string msg = error_of(t.write(dir_));
  EXPECT_ERROR_HAS(msg, "'motion_net.down.1.block.conv1.conv.weight' has shape [81, 2, 5]");
  EXPECT_ERROR_HAS(msg, "[81, 2, 4]");
  // a config that does not match the weights (the manifest is checked first)
  TinyModel u;
  u.header["config"]["detector"]["bev_layers"] = 2;
  const std::string msg2 = error_of(u.write(dir_));
  EXPECT_ERROR_HAS(msg2, "detector.backbone.convs.2.0.weight");
}

TEST_F(ModelLoader, WrongDtype) {
  TinyModel t;
  t.dtypes["detector.encoder.conv2.subm1.conv.weight"] = "F16";
  const std::string msg = error_of(t.write(dir_));
  EXPECT_ERROR_HAS(msg, "'detector.encoder.conv2.subm1.conv.weight' has dtype F16, expected F32");
}

TEST_F(ModelLoader, BadJson) {
  TinyModel t;
  std::string text = t.header.dump();
  text.resize(text.size() / 2);
  const std::string msg = error_of(t.write(dir_, text));
  EXPECT_ERROR_HAS(msg, "not valid JSON");
  EXPECT_ERROR_HAS(msg, "unit.json");
}

TEST_F(ModelLoader, ConfigFieldMissingOrOfTheWrongType) {
  TinyModel t;
  t.header["config"]["motion_net"].erase("enc_widths");
  std::string msg = error_of(t.write(dir_));
  EXPECT_ERROR_HAS(msg, "config.motion_net.enc_widths: field is missing");
  TinyModel u;
  u.header["config"]["detector"]["widths"] = "wide";
  msg = error_of(u.write(dir_));
  EXPECT_ERROR_HAS(msg, "config.detector.widths: expected an array of 5 integers");
  TinyModel v;
  v.header["config"]["window"]["n_scans"] = 2.5;
  msg = error_of(v.write(dir_));
  EXPECT_ERROR_HAS(msg, "config.window.n_scans: expected an integer");
  TinyModel w;
  w.header["config"]["fusion"]["instance_levels"] = {8, 3};
  msg = error_of(w.write(dir_));
  EXPECT_ERROR_HAS(msg, "config.fusion.instance_levels");
  TinyModel x;
  x.header.erase("bn_eps");
  msg = error_of(x.write(dir_));
  EXPECT_ERROR_HAS(msg, "bn_eps: field is missing");
  TinyModel y;
  y.header["config"]["detector"]["peak_kernel"] = 2;
  msg = error_of(y.write(dir_));
  EXPECT_ERROR_HAS(msg, "config.detector.peak_kernel: must be odd");
}

TEST_F(ModelLoader, ADetectorRangeWhoseDenseMapsWouldExhaustMemoryIsRefusedAtLoad) {
  // 32,000 cells a side (inside the grid limit): every dense BEV map of a scan would need GiBs.
  // The z range is kept, so every tensor still matches; only the load-time bound can refuse it.
  TinyModel t;
  auto& det = t.header["config"]["detector"];
  const double half = 16000 * det["voxel_size"].get<double>();
  det["point_range"][0] = -half;
  det["point_range"][1] = -half;
  det["point_range"][3] = half;
  det["point_range"][4] = half;
  const std::string msg = error_of(t.write(dir_));
  EXPECT_ERROR_HAS(msg, "config.detector.point_range: the detector's dense BEV maps would need");
  EXPECT_ERROR_HAS(msg, "MiB each");
  TinyModel shipped_range;  // the tiny model's own range loads
  EXPECT_LT(Model(shipped_range.write(dir_)).config().detector.largest_bev_map_bytes(), DetectorConfig::kMaxBevMapBytes);
}

TEST_F(ModelLoader, DecisionIsArgmaxWithoutASectionAndIsChecked) {
  TinyModel t;
  EXPECT_EQ(Model(t.write(dir_)).info().decision.rule, DecisionConfig::Rule::kArgmax);
  TinyModel u;
  u.header["config"]["decision"] = {{"rule", "threshold"}, {"moving_threshold", 0.75}, {"motion_head_weight", 0.5}};
  const DecisionConfig d = Model(u.write(dir_)).info().decision;
  EXPECT_EQ(d.rule, DecisionConfig::Rule::kThreshold);
  EXPECT_DOUBLE_EQ(d.moving_threshold, 0.75);
  EXPECT_DOUBLE_EQ(d.motion_head_weight, 0.5);
  TinyModel v;
  v.header["config"]["decision"] = {{"rule", "vote"}, {"moving_threshold", 0.5}, {"motion_head_weight", 0.0}};
  EXPECT_ERROR_HAS(error_of(v.write(dir_)), "config.decision.rule: is \"vote\"");
  TinyModel w;
  w.header["config"]["decision"] = {{"rule", "threshold"}, {"moving_threshold", 1.5}, {"motion_head_weight", 0.0}};
  EXPECT_ERROR_HAS(error_of(w.write(dir_)), "moving_threshold must be in [0, 1)");
  TinyModel x;
  x.header["config"]["decision"] = {{"rule", "argmax"}, {"moving_threshold", 0.5}, {"motion_head_weight", 0.5}};
  EXPECT_ERROR_HAS(error_of(x.write(dir_)), "needs rule 'threshold'");
  TinyModel y;
  y.header["config"]["decision"] = {{"rule", "threshold"}, {"motion_head_weight", 0.5}};
  EXPECT_ERROR_HAS(error_of(y.write(dir_)), "config.decision.moving_threshold: field is missing");
}

TEST_F(ModelLoader, AlphaStaticIsOffWhenAnOlderModelLacksIt) {
  TinyModel t;
  ASSERT_FALSE(t.header["config"]["refinement"].contains("alpha_static"));
  EXPECT_EQ(Model(t.write(dir_)).info().refinement.alpha_static, 0.0);
  TinyModel u;
  u.header["config"]["refinement"]["alpha_static"] = 0.45;
  EXPECT_DOUBLE_EQ(Model(u.write(dir_)).info().refinement.alpha_static, 0.45);
  TinyModel v;
  v.header["config"]["refinement"]["alpha_static"] = "half";
  EXPECT_ERROR_HAS(error_of(v.write(dir_)), "config.refinement.alpha_static: expected a number");
}

TEST_F(ModelLoader, MinBoxScoreIsZeroWithoutTheFieldAndIsChecked) {
  TinyModel t;
  ASSERT_FALSE(t.header["config"]["detector"].contains("min_box_score"));
  EXPECT_EQ(Model(t.write(dir_)).info().min_box_score, (MinBoxScore{0, 0, 0}));  // every box
  TinyModel u;
  u.header["config"]["detector"]["min_box_score"] = {0.3, 0.25, 0.5};
  EXPECT_EQ(Model(u.write(dir_)).info().min_box_score, (MinBoxScore{0.3, 0.25, 0.5}));
  TinyModel v;
  v.header["config"]["detector"]["min_box_score"] = {0.3, 0.25};
  EXPECT_ERROR_HAS(error_of(v.write(dir_)), "config.detector.min_box_score: expected an array of 3 numbers");
  TinyModel w;
  w.header["config"]["detector"]["min_box_score"] = {0.3, 1.5, 0.5};
  EXPECT_ERROR_HAS(error_of(w.write(dir_)), "config.detector.min_box_score[1]: expected a score in [0, 1] (Pedestrian)");
}

TEST_F(ModelLoader, RefinementValuesAreRangeChecked) {
  TinyModel t;
  t.header["config"]["refinement"]["alpha0"] = 1.5;
  EXPECT_ERROR_HAS(error_of(t.write(dir_)), "config.refinement.alpha0: expected a value in [0, 1], got 1.5");
  TinyModel u;
  u.header["config"]["refinement"]["theta0"] = 2.5;
  EXPECT_ERROR_HAS(error_of(u.write(dir_)), "config.refinement.theta0: expected an integer");
  TinyModel v;
  v.header["config"]["refinement"].erase("beta0");
  EXPECT_ERROR_HAS(error_of(v.write(dir_)), "config.refinement.beta0: field is missing");
}

TEST_F(ModelLoader, NonFiniteWeightAndBadOffsets) {
  TinyModel t;
  t.values["detector.head.heatmap.bias"][1] = NAN;
  std::string msg = error_of(t.write(dir_));
  EXPECT_ERROR_HAS(msg, "'detector.head.heatmap.bias' holds a non-finite value at flat index 1");
  // a header whose offsets point past the data
  TinyModel u;
  const std::string path = u.write(dir_);
  const fs::path st = dir_ / "unit.safetensors";
  std::ifstream in(st, std::ios::binary);
  std::string bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  in.close();
  uint64_t n = 0;
  for (int i = 7; i >= 0; --i) n = (n << 8) | static_cast<unsigned char>(bytes[static_cast<size_t>(i)]);
  json h = json::parse(bytes.substr(8, n));
  h["fusion.final.bn.bias"]["data_offsets"] = {0, 1u << 30};
  std::string hs = h.dump();
  std::ofstream out(st, std::ios::binary);
  const uint64_t m = hs.size();
  for (int i = 0; i < 8; ++i) out.put(static_cast<char>((m >> (8 * i)) & 0xff));
  out << hs << bytes.substr(8 + n);
  out.close();
  msg = error_of(path);
  EXPECT_ERROR_HAS(msg, "'fusion.final.bn.bias': data_offsets");
}

TEST_F(ModelLoader, MotionNetOnlyModelNeedsNoDetectorTensors) {
  json cfg = tiny_config();
  cfg["detector"] = {{"enabled", false}};
  cfg["fusion"] = {{"enabled", false}};
  TinyModel t(tiny_config());
  // manifest and tensors of MotionNet only
  for (auto it = t.shapes.begin(); it != t.shapes.end();) {
    if (it->first.rfind("motion_net.", 0) != 0) {
      t.values.erase(it->first);
      t.header["tensors"].erase(it->first);
      it = t.shapes.erase(it);
    } else {
      ++it;
    }
  }
  t.header["config"] = cfg;
  const Model m(t.write(dir_));
  EXPECT_FALSE(m.config().detector.enabled);
  EXPECT_TRUE(m.info().class_names.empty());
  ThreadPool pool(1);
  Network net(m, &pool);
  Window w;
  w.points = PointsXYZI::Random(200, 4) * 5.0f;
  w.t.assign(200, 0);
  for (int i = 100; i < 200; ++i) w.t[static_cast<size_t>(i)] = -1;
  w.n_current = 100;
  const NetworkOutput out = net.forward(w);
  EXPECT_EQ(out.logits.rows(), 100);
  EXPECT_TRUE(out.boxes.empty());
  EXPECT_EQ(out.logits, out.motion_logits);
}

TEST_F(ModelLoader, NetworkRunsAndDoesNotDependOnTheThreadCount) {
  TinyModel t;
  const Model m(t.write(dir_));
  // a small street-like window: a ground plane and a box of points, two scans
  std::mt19937 rng(3);
  std::uniform_real_distribution<float> u(-1.f, 1.f);
  Window w;
  const int n = 4000;
  w.points.resize(n, 4);
  w.t.resize(n);
  for (int i = 0; i < n; ++i) {
    const bool object = i % 4 == 0;
    w.points(i, 0) = object ? 5 + u(rng) : 15 * u(rng);
    w.points(i, 1) = object ? 3 + 0.5f * u(rng) : 15 * u(rng);
    w.points(i, 2) = object ? -1 + 0.7f * u(rng) : -1.7f + 0.05f * u(rng);
    w.points(i, 3) = 0.5f + 0.5f * u(rng);
    w.t[static_cast<size_t>(i)] = i < n / 2 ? 0 : -1;
  }
  w.points(7, 0) = 35;  // outside the detection range: logits 0, 0, 0
  w.n_current = n / 2;
  w.scans = 2;
  ThreadPool one(1), two(2);
  Network a(m, &one), b(m, &two);
  const NetworkOutput r1 = a.forward(w), r2 = b.forward(w);
  EXPECT_EQ(r1.logits.rows(), n / 2);
  EXPECT_EQ(r1.logits, r2.logits);
  EXPECT_EQ(r1.motion_logits, r2.motion_logits);
  EXPECT_EQ(r1.detections.size(), r2.detections.size());
  EXPECT_EQ(r1.logits.row(7), Eigen::RowVector3f::Zero());
  EXPECT_NE(r1.logits.row(8), Eigen::RowVector3f::Zero());
  for (size_t k = 0; k < r1.boxes.size(); ++k) {
    EXPECT_EQ(r1.detections.boxes[k], r2.detections.boxes[k]);
    EXPECT_FALSE(r1.boxes[k].moving);
    EXPECT_DOUBLE_EQ(r1.boxes[k].center.x(), r1.detections.boxes[k][0]);
  }
  // the trace holds every stage
  NetworkTrace trace;
  a.forward(w, &trace);
  for (const char* name : {"input.coords4d", "motion_net.out.feats", "detector.input.feats", "detector.bev",
                           "detector.head.1", "fusion.classifier.feats"})
    EXPECT_TRUE(trace.tensors.count(name)) << name;
}

TEST(NetworkInput, QuantisesWithAFloat32DivisionFloorAndFirstAppearance) {
  Window w;
  w.points.resize(4, 4);
  // 44.6f / 0.1f floors to 445, 44.6f * (1 / 0.1f) to 446; -29.500002f / 0.1f to -295, not -296;
  // -0.05 floors to -1 (not truncated to 0)
  w.points << 44.599998474121094f, -0.05f, -29.500001907348633f, 0.0f,  //
      1.0f, 1.0f, 1.0f, 0.0f,                                             //
      44.55f, -0.01f, -29.45f, 0.0f,                                      // same voxel as row 0 at t = 0
      44.55f, -0.01f, -29.45f, 0.0f;                                      // the same cell at t = -1
  w.t = {0, 0, 0, -1};
  w.n_current = 3;
  const NetworkInput in = make_network_input(w, 0.1);
  EXPECT_EQ(in.coords4d, (std::vector<int32_t>{445, -1, -295, 0, 10, 10, 10, 0, 445, -1, -295, -1}));
  EXPECT_EQ(in.point_site4d, (std::vector<int32_t>{0, 1, 0}));
  EXPECT_EQ(in.points.rows(), 3);
  const NetworkInput coarse = make_network_input(w, 0.2);
  EXPECT_EQ(coarse.coords4d[0], 222);  // 44.6f / 0.2f floors to 222, 44.6f * 5 to 223
  // scans are voxelised run by run (in parallel); a t in two runs falls back to the whole window,
  // both in order of first appearance
  ThreadPool pool(2);
  w.t = {0, -1, 0, 0};
  const NetworkInput mixed = make_network_input(w, 0.1, &pool);
  EXPECT_EQ(mixed.coords4d, (std::vector<int32_t>{445, -1, -295, 0, 10, 10, 10, -1}));
  EXPECT_EQ(mixed.point_site4d, (std::vector<int32_t>{0, 1, 0}));
  w.t = {0, 0, 0, -1};
  EXPECT_EQ(make_network_input(w, 0.1, &pool).coords4d, in.coords4d);
}

}  // namespace
}  // namespace insmos
