// A tiny valid exported model written from C++ (random weights), for the tests that load one
// (test_model.cpp breaks it in every way; test_motion_stream.cpp runs a causal one), and the
// fixture both use for the files.
#pragma once

#include <filesystem>
#include <fstream>
#include <map>
#include <random>
#include <string>
#include <vector>

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>
#include <unistd.h>

#include "insmos/model.hpp"

namespace insmos {
namespace test {

namespace fs = std::filesystem;
using json = nlohmann::json;

inline json tiny_config() {
  return json::parse(R"({
    "name": "unit",
    "window": {"n_scans": 3, "delta_t": 0.1, "max_range": 50.0},
    "motion_net": {"voxel_size": 0.2, "stem_kernel": [3, 3, 3, 1], "block_kernel": [3, 3, 3, 3],
                   "enc_widths": [2, 2, 4, 4], "dec_widths": [4, 2, 2]},
    "detector": {"enabled": true, "detach_motion": false, "point_range": [-20.0, -20.0, -3.0, 20.0, 20.0, 1.0],
                 "voxel_size": 0.1, "max_points_per_voxel": 5, "widths": [4, 4, 4, 4, 8], "out_width": 4,
                 "bev_width": 8, "bev_layers": 1, "up_width": 8, "classes": ["Car", "Pedestrian", "Cyclist"],
                 "score_threshold": 0.1, "peak_kernel": 3, "pre_max": 100, "nms_iou": 0.01, "post_max": 50},
    "fusion": {"enabled": true, "instance_levels": [8, 4, 2, 1]},
    "refinement": {"alpha0": 0.6, "alpha1": 0.3, "beta0": 1e-05, "beta1": 5, "theta0": 5, "theta1": 3,
                   "z_lift": 0.03, "match_xy": 1.0, "match_z": 0.5, "match_size": 0.25}
  })");
}

/// A valid model (random weights, BatchNorm with positive variances) that tests then break.
struct TinyModel {
  json header;
  std::map<std::string, std::vector<int64_t>> shapes;
  std::map<std::string, std::vector<float>> values;
  std::map<std::string, std::string> dtypes;  // override per tensor (default F32)

  explicit TinyModel(const json& config = tiny_config()) {
    header = {{"format", "insmos-model"}, {"version", 1}, {"config", config},
              {"bn_eps", {{"motion_net", 1e-5}, {"detector", 1e-3}, {"fusion", 1e-3}}},
              {"bn_folded", false}, {"safetensors", "unit.safetensors"}};
    ModelConfig parsed;  // the shapes come from the loader's own manifest of this architecture
    parsed.motion_net.voxel_size = config["motion_net"]["voxel_size"];
    for (int i = 0; i < 4; ++i) {
      parsed.motion_net.stem_kernel[i] = config["motion_net"]["stem_kernel"][i];
      parsed.motion_net.block_kernel[i] = config["motion_net"]["block_kernel"][i];
      parsed.motion_net.enc_widths[static_cast<size_t>(i)] = config["motion_net"]["enc_widths"][i];
    }
    for (int i = 0; i < 3; ++i) parsed.motion_net.dec_widths[static_cast<size_t>(i)] = config["motion_net"]["dec_widths"][i];
    const json& d = config["detector"];
    parsed.detector.enabled = d["enabled"];
    for (int i = 0; i < 6; ++i) parsed.detector.point_range[static_cast<size_t>(i)] = d["point_range"][i];
    parsed.detector.voxel_size = d["voxel_size"];
    for (int i = 0; i < 5; ++i) parsed.detector.widths[static_cast<size_t>(i)] = d["widths"][i];
    parsed.detector.out_width = d["out_width"];
    parsed.detector.bev_width = d["bev_width"];
    parsed.detector.bev_layers = d["bev_layers"];
    parsed.detector.up_width = d["up_width"];
    parsed.detector.classes = d["classes"].get<std::vector<std::string>>();
    parsed.fusion.enabled = config["fusion"]["enabled"];
    parsed.fusion.instance_levels = config["fusion"]["instance_levels"].get<std::vector<int>>();
    shapes = expected_tensors(parsed);
    std::mt19937 rng(7);
    std::uniform_real_distribution<float> u(-0.5f, 0.5f);
    for (const auto& [name, shape] : shapes) {
      int64_t n = 1;
      for (int64_t s : shape) n *= s;
      std::vector<float> v(static_cast<size_t>(n));
      const bool var = name.size() > 11 && name.compare(name.size() - 11, 11, "running_var") == 0;
      const bool gamma = name.size() > 9 && name.find(".bn.weight") != std::string::npos;
      for (float& x : v) x = var ? 0.5f + std::abs(u(rng)) : gamma ? 1.0f + u(rng) : u(rng);
      values[name] = std::move(v);
    }
    json manifest = json::object();
    for (const auto& [name, shape] : shapes) manifest[name] = shape;
    header["tensors"] = manifest;
  }

  /// Writes DIR/unit.json and DIR/<header.safetensors>; returns the .json path.
  std::string write(const fs::path& dir, const std::string& json_text = "") const {
    fs::create_directories(dir);
    std::ofstream(dir / "unit.json") << (json_text.empty() ? header.dump(1) : json_text);
    json st = json::object();
    std::string data;
    for (const auto& [name, v] : values) {
      const auto it = dtypes.find(name);
      const std::string dtype = it == dtypes.end() ? "F32" : it->second;
      const size_t begin = data.size();
      if (dtype == "F16") {
        data.append(v.size() * 2, '\0');
      } else {
        data.append(reinterpret_cast<const char*>(v.data()), v.size() * 4);
      }
      std::vector<int64_t> shape = shapes.count(name) ? shapes.at(name) : std::vector<int64_t>{static_cast<int64_t>(v.size())};
      st[name] = {{"dtype", dtype}, {"shape", shape}, {"data_offsets", {begin, data.size()}}};
    }
    st["__metadata__"] = {{"format", "insmos-model"}};
    std::string h = st.dump();
    std::ofstream out(dir / header["safetensors"].get<std::string>(), std::ios::binary);
    const uint64_t n = h.size();
    for (int i = 0; i < 8; ++i) out.put(static_cast<char>((n >> (8 * i)) & 0xff));
    out << h << data;
    return (dir / "unit.json").string();
  }
};

/// A test with a scratch folder of its own for model files (dir_, removed after the test).
class ModelFileTest : public ::testing::Test {
 protected:
  void SetUp() override {
    const ::testing::TestInfo* info = ::testing::UnitTest::GetInstance()->current_test_info();
    dir_ = fs::temp_directory_path() /
           ("insmos_test_" + std::to_string(::getpid()) + "_" + info->test_suite_name() + "_" + info->name());
    fs::remove_all(dir_);
  }
  void TearDown() override { fs::remove_all(dir_); }

  /// The ModelError message of loading `path` ("" when it loads).
  static std::string error_of(const std::string& path) {
    try {
      Model m(path);
    } catch (const ModelError& e) {
      return e.what();
    }
    return "";
  }
  fs::path dir_;
};

#define EXPECT_ERROR_HAS(msg, part) EXPECT_NE((msg).find(part), std::string::npos) << "message: " << (msg)

}  // namespace test
}  // namespace insmos
