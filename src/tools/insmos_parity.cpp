// insmos_parity: runs the C++ network on the window of a Python parity fixture and compares every
// intermediate tensor with the Python reference's, row by row (docs/NETWORK_CPP.md).
//
//   insmos_parity --model M.json --fixtures F/fixtures.safetensors [--window W.safetensors]
//                 [--tol 1e-4] [--threads N] [--json report.json] [--quiet]
//
// The fixtures come from `train.py export --fixtures` (export.write_fixtures); the optional window
// file (window.points (M, 4) f32, window.t (M,) i32/i64, window.n_current (1,)) lets the tool
// start from the raw window points (quantisation and voxelisation included); without it the
// network starts from the fixture's input.coords4d / point_site4d / points.
//
// Comparison: integer tensors (coordinates, point -> site indices) must be identical; a float
// tensor must have the same shape and max_i |c_i − p_i| <= tol · max(1, max_i |p_i|) (the max
// norm of the difference relative to the tensor's own scale; the per-element ratio
// |c − p| / max(1, |p|) is printed too); decoded boxes: same count and labels, every box value
// and score |c − p| <= tol · max(1, |p|). Exit code 0 when
// everything passes, 1 when something differs, 2 on a usage or load error.
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <iostream>
#include <set>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "insmos/model.hpp"
#include "insmos/network.hpp"
#include "insmos/nn/thread_pool.hpp"

using namespace insmos;

namespace {

struct Result {
  Result(std::string n, std::string k, std::vector<int64_t> s) : name(std::move(n)), kind(std::move(k)), shape(std::move(s)) {}
  std::string name;
  std::string kind;  // "int", "float", "boxes"
  std::vector<int64_t> shape;
  double max_abs = 0;     // max |c − p|
  double max_scaled = 0;  // max |c − p| / max(1, |p|) (per element)
  double ref_max = 0;     // max |p|
  double rel = 0;         // max_abs / max(1, ref_max): the gated value for float tensors
  int64_t mismatches = 0; // ints: differing values; boxes: values over tol
  bool pass = true;
  std::string note;
};

std::string shape_str(const std::vector<int64_t>& s) {
  std::string out = "(";
  for (size_t i = 0; i < s.size(); ++i) out += (i ? "," : "") + std::to_string(s[i]);
  return out + ")";
}

Result compare_floats(const std::string& name, const std::vector<float>& c, const std::vector<int64_t>& c_shape,
                      const std::vector<float>& p, const std::vector<int64_t>& p_shape, double tol) {
  Result r{name, "float", p_shape};
  if (c_shape != p_shape) {
    r.pass = false;
    r.note = "shape " + shape_str(c_shape) + " vs reference " + shape_str(p_shape);
    return r;
  }
  int64_t worst = -1;
  for (size_t i = 0; i < p.size(); ++i) {
    const double ref = p[i], got = c[i];
    double d = std::abs(got - ref);
    if (std::isnan(d)) d = INFINITY;
    r.ref_max = std::max(r.ref_max, std::abs(ref));
    r.max_scaled = std::max(r.max_scaled, d / std::max(1.0, std::abs(ref)));
    if (worst < 0 || d > r.max_abs) {
      r.max_abs = d;
      worst = static_cast<int64_t>(i);
    }
  }
  r.rel = r.max_abs / std::max(1.0, r.ref_max);
  if (!(r.rel <= tol)) {
    r.pass = false;
    const int64_t cols = p_shape.size() >= 2 ? p_shape.back() : 1;
    r.note = "worst at row " + std::to_string(worst / cols) + " col " + std::to_string(worst % cols) + ": " +
             std::to_string(c[static_cast<size_t>(worst)]) + " vs " + std::to_string(p[static_cast<size_t>(worst)]);
  }
  return r;
}

Result compare_ints(const std::string& name, const std::vector<int32_t>& c, const std::vector<int64_t>& c_shape,
                    const std::vector<int32_t>& p, const std::vector<int64_t>& p_shape) {
  Result r{name, "int", p_shape};
  if (c_shape != p_shape) {
    r.pass = false;
    r.note = "shape " + shape_str(c_shape) + " vs reference " + shape_str(p_shape);
    return r;
  }
  int64_t first_bad = -1;
  for (size_t i = 0; i < p.size(); ++i)
    if (c[i] != p[i]) {
      ++r.mismatches;
      if (first_bad < 0) first_bad = static_cast<int64_t>(i);
    }
  if (r.mismatches) {
    r.pass = false;
    const int64_t cols = p_shape.size() >= 2 ? p_shape.back() : 1;
    r.note = "first at row " + std::to_string(first_bad / cols) + ": " + std::to_string(c[static_cast<size_t>(first_bad)]) +
             " vs " + std::to_string(p[static_cast<size_t>(first_bad)]);
  }
  return r;
}

std::vector<int64_t> shape_of(const SafetensorsFile& f, const std::string& name) { return f.entry(name).shape; }

int usage() {
  std::cerr << "usage: insmos_parity --model M.json --fixtures F/fixtures.safetensors [--window W.safetensors]\n"
               "                     [--tol 1e-4] [--threads N] [--json report.json] [--quiet]\n";
  return 2;
}

}  // namespace

int main(int argc, char** argv) {
  std::string model_path, fixtures_path, window_path, json_path;
  double tol = 1e-4;
  int threads = 1;
  bool quiet = false;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    auto value = [&]() -> std::string {
      if (i + 1 >= argc) {
        std::cerr << "insmos_parity: " << a << " needs a value\n";
        std::exit(2);
      }
      return argv[++i];
    };
    if (a == "--model") model_path = value();
    else if (a == "--fixtures") fixtures_path = value();
    else if (a == "--window") window_path = value();
    else if (a == "--tol") tol = std::stod(value());
    else if (a == "--threads") threads = std::stoi(value());
    else if (a == "--json") json_path = value();
    else if (a == "--quiet") quiet = true;
    else if (a == "-h" || a == "--help") return usage(), 0;
    else {
      std::cerr << "insmos_parity: unknown argument " << a << "\n";
      return usage();
    }
  }
  if (model_path.empty() || fixtures_path.empty()) return usage();

  std::vector<Result> results;
  NetworkTrace trace;
  NetworkOutput out;
  try {
    const Model model(model_path);
    const SafetensorsFile fx(fixtures_path);
    ThreadPool pool(threads);
    Network net(model, &pool);
    if (!window_path.empty()) {
      const SafetensorsFile wf(window_path);
      Window w;
      const std::vector<float> pts = wf.floats("window.points");
      const int64_t m = static_cast<int64_t>(pts.size() / 4);
      w.points = Eigen::Map<const PointsXYZI>(pts.data(), m, 4);
      w.t = wf.ints("window.t");
      w.n_current = wf.ints("window.n_current").at(0);
      w.scans = 0;
      for (int32_t t : w.t) w.scans = std::max(w.scans, 1 - t);
      out = net.forward(w, &trace);
    } else {
      NetworkInput in;
      in.coords4d = fx.ints("input.coords4d");
      in.point_site4d = fx.ints("input.point_site4d");
      const std::vector<float> pts = fx.floats("input.points");
      in.points = Eigen::Map<const PointsXYZI>(pts.data(), static_cast<int64_t>(pts.size() / 4), 4);
      out = net.forward(in, &trace);
    }
    trace.add_matrix("output.logits", out.logits.data(), out.logits.rows(), 3);

    // every tensor the fixture and the trace both hold, in the fixture's (sorted) order
    std::set<std::string> skipped;
    for (const auto& [name, entry] : fx.entries()) {
      auto it = trace.tensors.find(name);
      if (name.rfind("detector.boxes", 0) == 0 || name == "detector.labels" || name == "detector.scores") continue;
      if (it == trace.tensors.end()) {
        skipped.insert(name);
        continue;
      }
      const TraceTensor& t = it->second;
      if (t.is_int) results.push_back(compare_ints(name, t.ints, t.shape, fx.ints(name), entry.shape));
      else results.push_back(compare_floats(name, t.floats, t.shape, fx.floats(name), entry.shape, tol));
    }
    // a network tensor recorded in C++ must exist in the fixture too (a module the Python side
    // did not record is a parity gap), except the C++-only input tensors
    for (const auto& [name, t] : trace.tensors)
      if (!fx.has(name)) {
        Result r{name, t.is_int ? "int" : "float", t.shape};
        r.pass = false;
        r.note = "recorded by C++ but not in the fixture";
        results.push_back(r);
      }
    // decoded boxes
    {
      Result r{"detector.boxes", "boxes", shape_of(fx, "detector.boxes")};
      const std::vector<float> pb = fx.floats("detector.boxes");
      const std::vector<int32_t> pl = fx.ints("detector.labels");
      const std::vector<float> ps = fx.floats("detector.scores");
      const Detections& d = out.detections;
      if (pl.size() != d.size()) {
        r.pass = false;
        r.note = std::to_string(d.size()) + " boxes vs " + std::to_string(pl.size()) + " in the reference";
      } else {
        for (size_t k = 0; k < d.size(); ++k) {
          if (d.labels[k] != pl[k]) {
            ++r.mismatches;
            r.note = "label of box " + std::to_string(k) + " differs";
          }
          for (int j = 0; j < 8; ++j) {
            const double ref = j < 7 ? pb[7 * k + static_cast<size_t>(j)] : ps[k];
            const double got = j < 7 ? d.boxes[k][static_cast<size_t>(j)] : d.scores[k];
            const double diff = std::abs(got - ref), scaled = diff / std::max(1.0, std::abs(ref));
            r.max_abs = std::max(r.max_abs, diff);
            r.max_scaled = std::max(r.max_scaled, scaled);
            r.rel = r.max_scaled;
            r.ref_max = std::max(r.ref_max, std::abs(ref));
            if (!(scaled <= tol)) {
              ++r.mismatches;
              if (r.note.empty()) r.note = "box " + std::to_string(k) + " value " + std::to_string(j) + ": " +
                                           std::to_string(got) + " vs " + std::to_string(ref);
            }
          }
        }
        r.pass = r.mismatches == 0;
        r.note = std::to_string(d.size()) + " boxes" + (r.note.empty() ? "" : "; " + r.note);
      }
      results.push_back(r);
    }
    if (!quiet && !skipped.empty()) {
      std::cout << "not compared (Segmenter-level outputs of the fixture):";
      for (const auto& s : skipped) std::cout << " " << s;
      std::cout << "\n";
    }
  } catch (const std::exception& e) {
    std::cerr << "insmos_parity: " << e.what() << "\n";
    return 2;
  }

  bool all = true;
  for (const Result& r : results) all = all && r.pass;
  if (!quiet || !all) {
    std::printf("%-36s %-18s %10s %10s %10s %10s\n", "tensor", "shape", "max|ref|", "max abs", "rel", "elem");
    for (const Result& r : results) {
      if (quiet && r.pass) continue;
      if (r.kind == "int")
        std::printf("%-36s %-18s %10s %10s %10s %10s  %s %s\n", r.name.c_str(), shape_str(r.shape).c_str(), "", "",
                    r.mismatches ? (std::to_string(r.mismatches) + " differ").c_str() : "identical", "",
                    r.pass ? "ok" : "FAIL", r.note.c_str());
      else
        std::printf("%-36s %-18s %10.4g %10.3g %10.3g %10.3g  %s %s\n", r.name.c_str(), shape_str(r.shape).c_str(),
                    r.ref_max, r.max_abs, r.rel, r.max_scaled, r.pass ? "ok" : "FAIL", r.note.c_str());
    }
  }
  std::printf("parity: %zu tensors compared, %s (tolerance %.1e: rel = max|c - p| / max(1, max|p|) per tensor, "
              "per element for boxes; elem = max of |c - p| / max(1, |p|))\n",
              results.size(), all ? "all pass" : "SOME DIFFER", tol);
  std::printf("timings (ms):");
  for (const auto& [stage, ms] : out.stage_ms) std::printf(" %s %.1f", stage.c_str(), ms);
  std::printf("\n");
  if (!json_path.empty()) {
    nlohmann::json j;
    j["pass"] = all;
    j["tolerance"] = tol;
    j["boxes"] = out.detections.size();
    for (const Result& r : results)
      j["tensors"][r.name] = {{"kind", r.kind}, {"shape", r.shape}, {"max_abs", r.max_abs},
                              {"max_scaled", r.max_scaled}, {"ref_max", r.ref_max}, {"rel", r.rel},
                              {"mismatches", r.mismatches}, {"pass", r.pass}, {"note", r.note}};
    for (const auto& [stage, ms] : out.stage_ms) j["stage_ms"][stage] = ms;
    std::ofstream(json_path) << j.dump(1) << "\n";
  }
  return all ? 0 : 1;
}
