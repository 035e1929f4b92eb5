// Loader of exported models (include/insmos/model.hpp; the writer is training/insmos_train/export.py).
#include "insmos/model.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <set>
#include <sstream>

#include <nlohmann/json.hpp>

#include "insmos/motion_net.hpp"  // motion_kernel, check_window

namespace insmos {

namespace {

namespace fs = std::filesystem;
using json = nlohmann::json;

constexpr const char* kFormat = "insmos-model";
constexpr int kVersion = 1;

std::string shape_string(const std::vector<int64_t>& shape) {
  std::string s = "[";
  for (size_t i = 0; i < shape.size(); ++i) s += (i ? ", " : "") + std::to_string(shape[i]);
  return s + "]";
}

std::string short_dump(const json& j) {
  std::string s = j.dump();
  return s.size() > 80 ? s.substr(0, 77) + "..." : s;
}

/// Typed access to a JSON object with errors naming the file and the dotted field.
class Fields {
 public:
  Fields(const json& j, std::string where, std::string file) : j_(j), where_(std::move(where)), file_(std::move(file)) {
    if (!j_.is_object()) fail(where_, "expected an object, got " + short_dump(j_));
  }

  [[noreturn]] void fail(const std::string& field, const std::string& what) const {
    throw ModelError("model " + file_ + ": " + field + ": " + what);
  }
  std::string name(const std::string& key) const { return where_.empty() ? key : where_ + "." + key; }
  bool has(const std::string& key) const { return j_.contains(key); }

  const json& get(const std::string& key) const {
    auto it = j_.find(key);
    if (it == j_.end()) fail(name(key), "field is missing");
    return *it;
  }
  Fields section(const std::string& key) const { return Fields(get(key), name(key), file_); }

  bool boolean(const std::string& key) const {
    const json& v = get(key);
    if (!v.is_boolean()) fail(name(key), "expected true or false, got " + short_dump(v));
    return v.get<bool>();
  }
  int integer(const std::string& key, int lo = std::numeric_limits<int>::min()) const {
    return as_int(get(key), name(key), lo);
  }
  double number(const std::string& key) const {
    const json& v = get(key);
    if (!v.is_number()) fail(name(key), "expected a number, got " + short_dump(v));
    const double d = v.get<double>();
    if (!std::isfinite(d)) fail(name(key), "not a finite number");
    return d;
  }
  double positive(const std::string& key) const {
    const double d = number(key);
    if (!(d > 0)) fail(name(key), "expected a positive number, got " + short_dump(get(key)));
    return d;
  }
  std::string string(const std::string& key) const {
    const json& v = get(key);
    if (!v.is_string()) fail(name(key), "expected a string, got " + short_dump(v));
    return v.get<std::string>();
  }
  std::vector<int> integers(const std::string& key, int n, int lo) const {
    const json& v = get(key);
    if (!v.is_array() || (n >= 0 && static_cast<int>(v.size()) != n))
      fail(name(key), "expected an array of " + (n >= 0 ? std::to_string(n) + " " : std::string()) +
                          "integers, got " + short_dump(v));
    std::vector<int> out;
    for (size_t i = 0; i < v.size(); ++i) out.push_back(as_int(v[i], name(key) + "[" + std::to_string(i) + "]", lo));
    return out;
  }
  std::vector<double> numbers(const std::string& key, int n) const {
    const json& v = get(key);
    if (!v.is_array() || static_cast<int>(v.size()) != n)
      fail(name(key), "expected an array of " + std::to_string(n) + " numbers, got " + short_dump(v));
    std::vector<double> out;
    for (size_t i = 0; i < v.size(); ++i) {
      if (!v[i].is_number() || !std::isfinite(v[i].get<double>()))
        fail(name(key) + "[" + std::to_string(i) + "]", "expected a number, got " + short_dump(v[i]));
      out.push_back(v[i].get<double>());
    }
    return out;
  }
  std::vector<std::string> strings(const std::string& key) const {
    const json& v = get(key);
    if (!v.is_array()) fail(name(key), "expected an array of strings, got " + short_dump(v));
    std::vector<std::string> out;
    for (size_t i = 0; i < v.size(); ++i) {
      if (!v[i].is_string()) fail(name(key) + "[" + std::to_string(i) + "]", "expected a string, got " + short_dump(v[i]));
      out.push_back(v[i].get<std::string>());
    }
    return out;
  }

 private:
  int as_int(const json& v, const std::string& field, int lo) const {
    if (!v.is_number_integer()) fail(field, "expected an integer, got " + short_dump(v));
    const int64_t x = v.get<int64_t>();
    if (x < lo || x > std::numeric_limits<int>::max())
      fail(field, "expected an integer >= " + std::to_string(lo) + ", got " + std::to_string(x));
    return static_cast<int>(x);
  }

  const json& j_;
  std::string where_, file_;
};

Vec4i vec4(const std::vector<int>& v) { return Vec4i{v[0], v[1], v[2], v[3]}; }

ModelConfig parse_config(const Fields& cfg) {
  ModelConfig c;
  {
    const Fields m = cfg.section("motion_net");
    MotionNetConfig& mn = c.motion_net;
    mn.voxel_size = m.positive("voxel_size");
    mn.stem_kernel = vec4(m.integers("stem_kernel", 4, 1));
    mn.block_kernel = vec4(m.integers("block_kernel", 4, 1));
    const auto enc = m.integers("enc_widths", 4, 1);
    const auto dec = m.integers("dec_widths", 3, 1);
    std::copy(enc.begin(), enc.end(), mn.enc_widths.begin());
    std::copy(dec.begin(), dec.end(), mn.dec_widths.begin());
    // Both optional (motion_net.py: cfg.get(…, default)): models exported before them are sensor
    // frame, centred kernels.
    mn.causal = m.has("causal") ? m.boolean("causal") : false;
    const std::string frame = m.has("frame") ? m.string("frame") : "sensor";
    if (frame == "sensor") {
      mn.frame = MotionFrame::kSensor;
    } else if (frame == "odometry") {
      mn.frame = MotionFrame::kOdometry;
    } else {
      m.fail(m.name("frame"), "is \"" + frame + "\", expected \"sensor\" or \"odometry\"");
    }
    for (const auto& [key, size] : {std::pair<const char*, Vec4i>{"stem_kernel", mn.stem_kernel},
                                    std::pair<const char*, Vec4i>{"block_kernel", mn.block_kernel}}) {
      try {
        motion_kernel(size, mn.causal);  // an even k_t needs causal
      } catch (const std::invalid_argument& e) {
        m.fail(m.name(key), e.what());
      }
    }
  }
  {
    const Fields d = cfg.section("detector");
    DetectorConfig& det = c.detector;
    det.enabled = d.boolean("enabled");
    if (det.enabled) {
      const auto r = d.numbers("point_range", 6);
      std::copy(r.begin(), r.end(), det.point_range.begin());
      det.voxel_size = d.positive("voxel_size");
      for (int k = 0; k < 3; ++k)
        if (!(r[3 + k] > r[k])) d.fail(d.name("point_range"), "every maximum must exceed its minimum");
      det.max_points_per_voxel = d.integer("max_points_per_voxel", 1);
      const auto w = d.integers("widths", 5, 1);
      std::copy(w.begin(), w.end(), det.widths.begin());
      det.out_width = d.integer("out_width", 1);
      det.bev_width = d.integer("bev_width", 1);
      det.bev_layers = d.integer("bev_layers", 0);
      det.up_width = d.integer("up_width", 1);
      det.classes = d.strings("classes");
      if (det.classes.empty()) d.fail(d.name("classes"), "needs at least one class");
      if (det.classes.size() > kNumObjectClasses)
        d.fail(d.name("classes"), "at most " + std::to_string(kNumObjectClasses) +
                                      " classes (Box::cls is an ObjectClass), got " + std::to_string(det.classes.size()));
      det.score_threshold = d.number("score_threshold");
      det.peak_kernel = d.has("peak_kernel") ? d.integer("peak_kernel", 0) : 0;  // Python: .get(…, 0)
      if (det.peak_kernel > 1 && det.peak_kernel % 2 == 0)
        d.fail(d.name("peak_kernel"), "must be odd (max_pool2d with padding k // 2 keeps the map size only then)");
      det.pre_max = d.integer("pre_max", 0);
      det.nms_iou = d.number("nms_iou");
      det.post_max = d.integer("post_max", 0);
      const Vec4i g = det.grid_shape();
      for (int k = 0; k < 3; ++k)
        if (g[k] < 1 || g[k] > 32767) d.fail(d.name("point_range"), "the voxel grid must have 1 … 32767 cells per axis");
      if (det.bev_height() < 1)
        d.fail(d.name("point_range"), "the z range is too small for the encoder (no cell left after conv_out)");
      const double bev_bytes = det.largest_bev_map_bytes();
      if (bev_bytes > DetectorConfig::kMaxBevMapBytes)
        d.fail(d.name("point_range"), "the detector's dense BEV maps would need " +
                                          std::to_string(static_cast<int64_t>(bev_bytes / (1 << 20))) +
                                          " MiB each (range / voxel_size too large for the widths; at most " +
                                          std::to_string(static_cast<int64_t>(DetectorConfig::kMaxBevMapBytes / (1 << 20))) +
                                          " MiB)");
    }
  }
  {
    const Fields f = cfg.section("fusion");
    c.fusion.enabled = f.boolean("enabled");
    if (c.fusion.enabled) {
      if (!c.detector.enabled) f.fail(f.name("enabled"), "the fusion module needs the detector (detector.enabled)");
      c.fusion.instance_levels = f.integers("instance_levels", -1, 1);
      for (int s : c.fusion.instance_levels)
        if (s != 8 && s != 4 && s != 2 && s != 1)
          f.fail(f.name("instance_levels"), "may only hold strides 8, 4, 2, 1, got " + std::to_string(s));
    }
  }
  return c;
}

// Optional (models exported before train.py calibrate have none: the paper's argmax).
DecisionConfig parse_decision(const Fields& cfg) {
  DecisionConfig c;
  if (!cfg.has("decision")) return c;
  const Fields d = cfg.section("decision");
  const std::string rule = d.string("rule");
  if (rule == "argmax") {
    c.rule = DecisionConfig::Rule::kArgmax;
  } else if (rule == "threshold") {
    c.rule = DecisionConfig::Rule::kThreshold;
  } else {
    d.fail(d.name("rule"), "is \"" + rule + "\", expected \"argmax\" or \"threshold\"");
  }
  c.moving_threshold = d.number("moving_threshold");
  c.motion_head_weight = d.number("motion_head_weight");
  try {
    validate(c);
  } catch (const std::invalid_argument& e) {
    cfg.fail(cfg.name("decision"), e.what());
  }
  return c;
}

// Every parameter of the table (refinement_parameters.def), range-checked; an optional one
// (alpha_static) that a model exported before it existed lacks keeps its default (off, as the
// paper).
RefinementConfig parse_refinement(const Fields& r) {
  RefinementConfig c;
  for (const RefinementParameter& p : refinement_parameters()) {
    if (p.optional && !r.has(p.name)) continue;
    const double value = p.integer ? r.integer(p.name) : r.number(p.name);
    try {
      p.set(c, value);
    } catch (const std::invalid_argument& e) {
      r.fail(r.name(p.name), std::string(e.what()).substr(std::string(p.name).size() + 2));
    }
  }
  return c;
}

// Optional (models calibrated before it existed answer every box): one number in [0, 1] per
// class of detector.classes, in that order.
MinBoxScore parse_min_box_score(const Fields& d, const DetectorConfig& det) {
  MinBoxScore m{};
  if (!d.has("min_box_score")) return m;
  const std::vector<double> v = d.numbers("min_box_score", det.n_classes());
  for (std::size_t k = 0; k < v.size(); ++k) {
    if (!(v[k] >= 0.0 && v[k] <= 1.0))
      d.fail(d.name("min_box_score") + "[" + std::to_string(k) + "]",
             "expected a score in [0, 1] (" + det.classes[k] + "), got " + std::to_string(v[k]));
    m[k] = v[k];
  }
  return m;
}

// ---------------------------------------------------------------- the manifest
using Manifest = std::map<std::string, std::vector<int64_t>>;

void add_conv_bn(Manifest& m, const std::string& prefix, int64_t volume, int64_t c_in, int64_t c_out) {
  m[prefix + ".conv.weight"] = {volume, c_in, c_out};
  for (const char* p : {"weight", "bias", "running_mean", "running_var"}) m[prefix + ".bn." + p] = {c_out};
}
void add_bn(Manifest& m, const std::string& prefix, int64_t c) {
  for (const char* p : {"weight", "bias", "running_mean", "running_var"}) m[prefix + "." + p] = {c};
}
void add_linear(Manifest& m, const std::string& prefix, int64_t c_in, int64_t c_out) {
  m[prefix + ".linear.weight"] = {c_out, c_in};
  m[prefix + ".linear.bias"] = {c_out};
}
int64_t volume_of(const Vec4i& k) { return int64_t{k[0]} * k[1] * k[2] * k[3]; }

void add_basic_block(Manifest& m, const std::string& prefix, int c_in, int c_out, int64_t volume) {
  add_conv_bn(m, prefix + ".conv1", volume, c_in, c_out);
  add_conv_bn(m, prefix + ".conv2", volume, c_out, c_out);
  if (c_in != c_out) add_conv_bn(m, prefix + ".shortcut", 1, c_in, c_out);
}

// ---------------------------------------------------------------- files
std::vector<unsigned char> read_file(const fs::path& path, const std::string& what) {
  std::error_code ec;
  if (!fs::exists(path, ec)) throw ModelError(what + " " + path.string() + " does not exist");
  if (fs::is_directory(path, ec)) throw ModelError(what + " " + path.string() + " is a directory");
  std::ifstream in(path, std::ios::binary);
  if (!in) throw ModelError(what + " " + path.string() + " cannot be opened");
  in.seekg(0, std::ios::end);
  const std::streamoff size = in.tellg();
  if (size < 0) throw ModelError(what + " " + path.string() + " cannot be read");
  in.seekg(0, std::ios::beg);
  std::vector<unsigned char> bytes(static_cast<size_t>(size));
  if (size > 0 && !in.read(reinterpret_cast<char*>(bytes.data()), size))
    throw ModelError(what + " " + path.string() + " cannot be read");
  return bytes;
}

bool host_is_little_endian() {
  const uint32_t one = 1;
  unsigned char b;
  std::memcpy(&b, &one, 1);
  return b == 1;
}

int dtype_size(const std::string& dtype) {
  if (dtype == "F64" || dtype == "I64" || dtype == "U64") return 8;
  if (dtype == "F32" || dtype == "I32" || dtype == "U32") return 4;
  if (dtype == "F16" || dtype == "BF16" || dtype == "I16" || dtype == "U16") return 2;
  if (dtype == "U8" || dtype == "I8" || dtype == "BOOL" || dtype == "F8_E4M3" || dtype == "F8_E5M2") return 1;
  return 0;
}

}  // namespace

// ---------------------------------------------------------------- configs
Vec4i DetectorConfig::grid_shape() const {
  Vec4i g{1, 1, 1, 1};
  for (int d = 0; d < 3; ++d) g[d] = static_cast<int32_t>(std::lround((point_range[3 + d] - point_range[d]) / voxel_size));
  return g;
}

int DetectorConfig::bev_height() const {
  // Python: z = (z + 2 - 3) // 2 + 1 three times, then (z - 3) // 2 + 1 (floor division).
  auto floordiv = [](int a, int b) { return a >= 0 ? a / b : -((-a + b - 1) / b); };
  int z = grid_shape()[2];
  for (int i = 0; i < 3; ++i) z = floordiv(z + 2 - 3, 2) + 1;
  return floordiv(z - 3, 2) + 1;
}

double DetectorConfig::largest_bev_map_bytes() const {
  // The BEV map (out_width · bev_height channels) and the backbone (bev_width) at 1/8 of the grid,
  // the upsampled map and the head (up_width) at 1/4; float32.
  const Vec4i g = grid_shape();
  const double cells8 = std::ceil(g[0] / 8.0) * std::ceil(g[1] / 8.0);
  const double at8 = cells8 * std::max<double>(static_cast<double>(out_width) * bev_height(), bev_width);
  return 4.0 * std::max(at8, 4.0 * cells8 * up_width);
}

bool FusionConfig::has_level(int stride) const {
  for (int s : instance_levels)
    if (s == stride) return true;
  return false;
}

std::map<std::string, std::vector<int64_t>> expected_tensors(const ModelConfig& config) {
  Manifest m;
  const MotionNetConfig& mn = config.motion_net;
  const auto& enc = mn.enc_widths;
  const auto& dec = mn.dec_widths;
  const int64_t kb = volume_of(mn.block_kernel);
  add_conv_bn(m, "motion_net.stem", volume_of(mn.stem_kernel), 1, enc[0]);
  for (int i = 0; i < 3; ++i) {
    const std::string p = "motion_net.down." + std::to_string(i);
    add_conv_bn(m, p + ".conv", 8, enc[i], enc[i]);
    add_basic_block(m, p + ".block", enc[i], enc[i + 1], kb);
  }
  int c_in = enc[3];
  for (int i = 0; i < 3; ++i) {
    const std::string p = "motion_net.up." + std::to_string(i);
    const int c_skip = enc[2 - i], c_out = dec[i];
    add_conv_bn(m, p + ".conv", 8, c_in, c_out);
    add_basic_block(m, p + ".block", c_out + c_skip, c_out, kb);
    c_in = c_out;
  }
  add_linear(m, "motion_net.out", dec[2], 3);

  const DetectorConfig& d = config.detector;
  if (!d.enabled) return m;
  const auto& w = d.widths;
  const std::string e = "detector.encoder.";
  add_conv_bn(m, e + "conv_input", 27, 7, w[0]);
  add_conv_bn(m, e + "conv1", 27, w[0], w[1]);
  for (int s = 0; s < 3; ++s) {
    const std::string p = e + "conv" + std::to_string(s + 2);
    add_conv_bn(m, p + ".down", 27, w[s + 1], w[s + 2]);
    add_conv_bn(m, p + ".subm1", 27, w[s + 2], w[s + 2]);
    add_conv_bn(m, p + ".subm2", 27, w[s + 2], w[s + 2]);
  }
  add_conv_bn(m, e + "conv_out", 3, w[4], d.out_width);
  const std::string b = "detector.backbone.";
  m[b + "convs.0.0.weight"] = {d.bev_width, int64_t{d.out_width} * d.bev_height(), 3, 3};
  add_bn(m, b + "convs.0.1", d.bev_width);
  for (int i = 1; i <= d.bev_layers; ++i) {
    m[b + "convs." + std::to_string(i) + ".0.weight"] = {d.bev_width, d.bev_width, 3, 3};
    add_bn(m, b + "convs." + std::to_string(i) + ".1", d.bev_width);
  }
  m[b + "up.0.weight"] = {d.bev_width, d.up_width, 2, 2};
  add_bn(m, b + "up.1", d.up_width);
  m["detector.head.heatmap.weight"] = {d.n_classes(), d.up_width, 1, 1};
  m["detector.head.heatmap.bias"] = {d.n_classes()};
  m["detector.head.box.weight"] = {8, d.up_width, 1, 1};
  m["detector.head.box.bias"] = {8};

  const FusionConfig& f = config.fusion;
  if (!f.enabled) return m;
  auto extra = [&](int s) { return f.has_level(s) ? d.n_classes() : 0; };
  const std::string u = "fusion.";
  add_conv_bn(m, u + "inv_out", 3, d.out_width, w[4]);
  add_conv_bn(m, u + "fuse8", 27, w[4] + extra(8), w[4]);
  auto add_ur = [&](const std::string& p, int c, int c_out) {
    add_conv_bn(m, p + ".transform.conv1", 27, c, c);
    add_conv_bn(m, p + ".transform.conv2", 27, c, c);
    add_conv_bn(m, p + ".merge", 27, 2 * c, c);
    if (c_out > 0) add_conv_bn(m, p + ".inverse", 27, c, c_out);
  };
  add_ur(u + "up8", w[4], w[3]);
  add_conv_bn(m, u + "fuse4", 27, w[3] + extra(4), w[3]);
  add_ur(u + "up4", w[3], w[2]);
  add_conv_bn(m, u + "fuse2", 27, w[2] + extra(2), w[2]);
  add_ur(u + "up2", w[2], w[1]);
  add_conv_bn(m, u + "fuse1", 27, w[1] + extra(1), w[1]);
  add_ur(u + "up1", w[1], 0);
  add_conv_bn(m, u + "refine", 27, w[1], w[1]);
  add_conv_bn(m, u + "final", 27, w[1] + extra(1), w[1]);
  add_linear(m, u + "classifier", w[1], 3);
  return m;
}

// ---------------------------------------------------------------- loading
Model::Model(const std::string& json_path) {
  const fs::path path(json_path);
  info_.path = json_path;
  const std::vector<unsigned char> raw = read_file(path, "model file");
  json header;
  try {
    header = json::parse(raw.begin(), raw.end());
  } catch (const json::exception& e) {
    throw ModelError("model " + json_path + ": not valid JSON (" + e.what() + ")");
  }
  const Fields top(header, "", json_path);
  const json& format = top.get("format");
  if (!format.is_string() || format.get<std::string>() != kFormat)
    top.fail("format", "is " + short_dump(format) + ", expected \"" + kFormat + "\" (not an exported InsMOS model?)");
  const json& version = top.get("version");
  if (!version.is_number_integer() || version.get<int64_t>() != kVersion)
    top.fail("version", "is " + short_dump(version) + ", this loader reads version " + std::to_string(kVersion));
  if (top.has("bn_folded") && top.get("bn_folded").is_boolean() && top.boolean("bn_folded"))
    top.fail("bn_folded", "is true; version 1 stores BatchNorm beside each conv (bn_folded = false)");

  const Fields cfg = top.section("config");
  config_ = parse_config(cfg);
  {
    const Fields eps = top.section("bn_eps");
    bn_eps_.motion_net = eps.positive("motion_net");
    if (config_.detector.enabled) bn_eps_.detector = eps.positive("detector");
    if (config_.fusion.enabled) bn_eps_.fusion = eps.positive("fusion");
  }
  info_.name = cfg.has("name") ? cfg.string("name") : path.stem().string();
  {
    const Fields win = cfg.section("window");
    info_.window.n_scans = win.integer("n_scans", 1);
    info_.window.delta_t = win.positive("delta_t");
    info_.window.max_range = win.positive("max_range");
    try {
      check_window(config_.motion_net, info_.window.n_scans);
    } catch (const std::invalid_argument& e) {
      win.fail(win.name("n_scans"), e.what());
    }
  }
  if (config_.detector.enabled) info_.class_names = config_.detector.classes;
  info_.refinement = parse_refinement(cfg.section("refinement"));
  info_.decision = parse_decision(cfg);
  if (config_.detector.enabled) info_.min_box_score = parse_min_box_score(cfg.section("detector"), config_.detector);

  // The manifest of the .json and the safetensors header must both hold every needed tensor.
  const Manifest expected = expected_tensors(config_);
  const Fields manifest = top.section("tensors");
  for (const auto& [name, shape] : expected) {
    if (!manifest.has(name))
      manifest.fail("tensors", "no entry '" + name + "' (the config needs it with shape " + shape_string(shape) +
                                   "; do the config and the weights match?)");
    const json& listed = manifest.get(name);
    std::vector<int64_t> got;
    bool ok = listed.is_array();
    if (ok)
      for (const json& d : listed) {
        if (!d.is_number_integer()) ok = false;
        else got.push_back(d.get<int64_t>());
      }
    if (!ok) manifest.fail(manifest.name(name), "expected a shape (array of integers), got " + short_dump(listed));
    if (got != shape)
      manifest.fail(manifest.name(name), "shape " + shape_string(got) + " in the manifest, the config needs " + shape_string(shape));
  }

  const std::string st_name = top.string("safetensors");
  const SafetensorsFile st((path.parent_path() / st_name).string());
  for (const auto& [name, shape] : expected) {
    const std::string where = "safetensors file " + st.path() + ": tensor '" + name + "'";
    auto it = st.entries().find(name);
    if (it == st.entries().end())
      throw ModelError(where + " is missing (the config needs it with shape " + shape_string(shape) + ")");
    const SafetensorsFile::Entry& e = it->second;
    if (e.dtype != "F32") throw ModelError(where + " has dtype " + e.dtype + ", expected F32");
    if (e.shape != shape)
      throw ModelError(where + " has shape " + shape_string(e.shape) + ", the config needs " + shape_string(shape));
    const int64_t numel = e.numel();
    Tensor t;
    t.shape = shape;
    t.data.resize(static_cast<size_t>(numel));
    if (numel) std::memcpy(t.data.data(), st.data(e), static_cast<size_t>(numel) * 4);
    for (int64_t i = 0; i < numel; ++i)
      if (!std::isfinite(t.data[static_cast<size_t>(i)]))
        throw ModelError(where + " holds a non-finite value at flat index " + std::to_string(i));
    tensors_.emplace(name, std::move(t));
  }
}

// ---------------------------------------------------------------- safetensors
int64_t SafetensorsFile::Entry::numel() const {
  int64_t n = 1;
  for (int64_t s : shape) n *= s;
  return n;
}

SafetensorsFile::SafetensorsFile(const std::string& path) : path_(path) {
  bytes_ = read_file(path, "safetensors file");
  if (!host_is_little_endian()) throw ModelError("safetensors file " + path + ": this reader needs a little-endian host");
  const uint64_t size = bytes_.size();
  if (size < 8)
    throw ModelError("safetensors file " + path + ": only " + std::to_string(size) +
                     " bytes, shorter than the 8-byte header length (truncated?)");
  uint64_t n = 0;
  for (int i = 7; i >= 0; --i) n = (n << 8) | bytes_[static_cast<size_t>(i)];
  if (n > size - 8)
    throw ModelError("safetensors file " + path + ": the header claims " + std::to_string(n) + " bytes but the file has " +
                     std::to_string(size - 8) + " after the length (truncated?)");
  json header;
  try {
    header = json::parse(bytes_.begin() + 8, bytes_.begin() + 8 + static_cast<std::ptrdiff_t>(n));
  } catch (const json::exception& e) {
    throw ModelError("safetensors file " + path + ": the header is not valid JSON (" + e.what() + ")");
  }
  if (!header.is_object()) throw ModelError("safetensors file " + path + ": the header is not a JSON object");
  data_start_ = 8 + n;
  const uint64_t data_size = size - data_start_;
  for (auto it = header.begin(); it != header.end(); ++it) {
    if (it.key() == "__metadata__") continue;
    const std::string where = "safetensors file " + path + ": tensor '" + it.key() + "'";
    const json& e = it.value();
    if (!e.is_object() || !e.contains("dtype") || !e.contains("shape") || !e.contains("data_offsets"))
      throw ModelError(where + ": the entry needs dtype, shape and data_offsets");
    Entry s;
    if (!e["dtype"].is_string()) throw ModelError(where + ": dtype is not a string");
    s.dtype = e["dtype"].get<std::string>();
    if (!e["shape"].is_array()) throw ModelError(where + ": shape is not an array");
    for (const json& d : e["shape"]) {
      if (!d.is_number_integer() || d.get<int64_t>() < 0)
        throw ModelError(where + ": shape " + short_dump(e["shape"]) + " is not a list of sizes");
      s.shape.push_back(d.get<int64_t>());
    }
    const json& off = e["data_offsets"];
    if (!off.is_array() || off.size() != 2 || !off[0].is_number_unsigned() || !off[1].is_number_unsigned())
      throw ModelError(where + ": data_offsets " + short_dump(off) + " is not [begin, end]");
    s.begin = off[0].get<uint64_t>();
    s.end = off[1].get<uint64_t>();
    if (s.begin > s.end || s.end > data_size)
      throw ModelError(where + ": data_offsets [" + std::to_string(s.begin) + ", " + std::to_string(s.end) +
                       ") lie outside the " + std::to_string(data_size) + " data bytes of the file (truncated?)");
    const int size_of = dtype_size(s.dtype);
    if (size_of && s.end - s.begin != static_cast<uint64_t>(s.numel()) * static_cast<uint64_t>(size_of))
      throw ModelError(where + ": data_offsets span " + std::to_string(s.end - s.begin) + " bytes, shape " +
                       shape_string(s.shape) + " in " + s.dtype + " needs " + std::to_string(s.numel() * size_of));
    entries_.emplace(it.key(), std::move(s));
  }
}

const SafetensorsFile::Entry& SafetensorsFile::entry(const std::string& name) const {
  auto it = entries_.find(name);
  if (it == entries_.end()) throw ModelError("safetensors file " + path_ + ": no tensor '" + name + "'");
  return it->second;
}

std::vector<float> SafetensorsFile::floats(const std::string& name) const {
  const Entry& e = entry(name);
  if (e.dtype != "F32") throw ModelError("safetensors file " + path_ + ": tensor '" + name + "' has dtype " + e.dtype + ", expected F32");
  std::vector<float> out(static_cast<size_t>(e.numel()));
  if (!out.empty()) std::memcpy(out.data(), data(e), out.size() * 4);
  return out;
}

std::vector<int32_t> SafetensorsFile::ints(const std::string& name) const {
  const Entry& e = entry(name);
  const size_t n = static_cast<size_t>(e.numel());
  std::vector<int32_t> out(n);
  const unsigned char* p = data(e);
  if (e.dtype == "I32") {
    if (n) std::memcpy(out.data(), p, n * 4);
  } else if (e.dtype == "I64") {
    for (size_t i = 0; i < n; ++i) {
      int64_t v;
      std::memcpy(&v, p + 8 * i, 8);
      if (v < std::numeric_limits<int32_t>::min() || v > std::numeric_limits<int32_t>::max())
        throw ModelError("safetensors file " + path_ + ": tensor '" + name + "' holds a value beyond int32");
      out[i] = static_cast<int32_t>(v);
    }
  } else if (e.dtype == "U8" || e.dtype == "BOOL") {
    for (size_t i = 0; i < n; ++i) out[i] = p[i];
  } else {
    throw ModelError("safetensors file " + path_ + ": tensor '" + name + "' has dtype " + e.dtype + ", expected an integer type");
  }
  return out;
}

// ---------------------------------------------------------------- tensors
const Tensor& Model::tensor(const std::string& name) const {
  auto it = tensors_.find(name);
  if (it == tensors_.end()) throw ModelError("model " + info_.path + ": no tensor '" + name + "'");
  return it->second;
}

std::vector<float> Model::vector_of(const std::string& name) const { return tensor(name).data; }

ConvWeight Model::sparse_conv_bn(const std::string& prefix, double eps) const {
  const Tensor& w = tensor(prefix + ".conv.weight");
  ConvWeight cw(static_cast<int>(w.shape[0]), static_cast<int>(w.shape[1]), static_cast<int>(w.shape[2]), w.data);
  cw.fold_batch_norm(vector_of(prefix + ".bn.weight"), vector_of(prefix + ".bn.bias"),
                     vector_of(prefix + ".bn.running_mean"), vector_of(prefix + ".bn.running_var"),
                     static_cast<float>(eps));
  return cw;
}

ConvWeight Model::sparse_linear(const std::string& prefix) const {
  const Tensor& w = tensor(prefix + ".linear.weight");  // [c_out, c_in]
  const int c_out = static_cast<int>(w.shape[0]), c_in = static_cast<int>(w.shape[1]);
  std::vector<float> t(w.data.size());
  for (int o = 0; o < c_out; ++o)
    for (int i = 0; i < c_in; ++i) t[static_cast<size_t>(i) * c_out + o] = w.data[static_cast<size_t>(o) * c_in + i];
  return ConvWeight(1, c_in, c_out, std::move(t), vector_of(prefix + ".linear.bias"));
}

Conv2dWeight Model::conv2d(const std::string& conv, bool bias, const std::string& bn, double eps) const {
  const Tensor& w = tensor(conv + ".weight");
  Conv2dWeight cw(static_cast<int>(w.shape[0]), static_cast<int>(w.shape[1]), static_cast<int>(w.shape[2]),
                  static_cast<int>(w.shape[3]), w.data, bias ? vector_of(conv + ".bias") : std::vector<float>{});
  if (!bn.empty())
    cw.fold_batch_norm(vector_of(bn + ".weight"), vector_of(bn + ".bias"), vector_of(bn + ".running_mean"),
                       vector_of(bn + ".running_var"), static_cast<float>(eps));
  return cw;
}

ConvTranspose2dWeight Model::conv_transpose2d_bn(const std::string& conv, const std::string& bn, double eps) const {
  const Tensor& w = tensor(conv + ".weight");
  ConvTranspose2dWeight cw(static_cast<int>(w.shape[0]), static_cast<int>(w.shape[1]), static_cast<int>(w.shape[2]),
                           static_cast<int>(w.shape[3]), w.data);
  cw.fold_batch_norm(vector_of(bn + ".weight"), vector_of(bn + ".bias"), vector_of(bn + ".running_mean"),
                     vector_of(bn + ".running_var"), static_cast<float>(eps));
  return cw;
}

}  // namespace insmos
