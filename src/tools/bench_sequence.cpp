// bench_sequence: per-stage timings of the Segmenter over a KITTI-layout sequence, scan by scan, for
// several models, streaming on and off and thread counts, interleaved scan by scan in one run
// (docs/BENCHMARKS.md "Streaming MotionNet"). Streaming needs the scans before the timed one, so
// unlike bench_network (one window) this feeds every scan from --first to --last in order.
//
//   bench_sequence --sequence SEQ_DIR --model A.json [--model B.json ...] [--stream on|off|on,off]
//                  [--threads 1,2] [--first 0] [--last 39] [--from 13] [--stages]
//
// Each (model, streaming, threads) runs its own Segmenter over the same scans (read once, kept in
// memory); scan by scan every configuration processes the scan before the next scan is read, so
// drift on a shared machine hits them alike. --stream applies to streaming models (causal,
// odometry frame) only: another model runs once, windowed. The statistics cover scans --from ..
// --last (full windows by default: a 13-scan window is full from scan 12 on, 10-scan from 9).
// --stages adds the median of every finer network stage (NetworkOutput::stage_ms) per run.
// Prints median and 90th percentile of every stage in milliseconds, the machine's load before and
// after, and the command.
#include <algorithm>
#include <cmath>
#include <memory>
#include <thread>
#include <cstdio>
#include <cstdlib>
#include <iostream>
#include <map>
#include <optional>
#include <string>
#include <vector>

#include "insmos/kitti_io.hpp"
#include "insmos/model.hpp"
#include "insmos/segmenter.hpp"
#include "bench_args.hpp"

using namespace insmos;

namespace {

double quantile(std::vector<double> v, double q) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  // nearest rank: the smallest value with at least q of the values at or below it
  const size_t k = static_cast<size_t>(std::max(0.0, std::ceil(q * static_cast<double>(v.size())) - 1));
  return v[std::min(k, v.size() - 1)];
}

int usage() {
  std::cerr << "usage: bench_sequence --sequence SEQ_DIR --model A.json [--model B.json ...] [--stream on|off|on,off]\n"
               "                      [--threads 1,2] [--first 0] [--last 39] [--from 13] [--stages]\n";
  return 2;
}

struct Run {
  std::string model;
  bool stream;
  int threads;
  std::unique_ptr<Segmenter> seg;
  std::string label;
  std::vector<double> window, motion_net, detector, fusion, refinement, total;
  std::vector<std::string> stage_order;
  std::map<std::string, std::vector<double>> stages;
};

}  // namespace

int main(int argc, char** argv) {
  std::string seq_path;
  std::vector<std::string> models;
  std::vector<bool> streams{true, false};
  std::vector<int> threads{1, 2};
  int first = 0, last = 39, from = 13;
  bool stages = false;
  std::string command = argv[0];
  for (int i = 1; i < argc; ++i) command += std::string(" ") + argv[i];
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    auto value = [&]() -> std::string {
      if (i + 1 >= argc) std::exit(usage());
      return argv[++i];
    };
    if (a == "--sequence") seq_path = value();
    else if (a == "--model") models.push_back(value());
    else if (a == "--stream") {
      const std::optional<std::vector<bool>> modes = tools::parse_on_off(value());
      if (!modes) return usage();
      streams = *modes;
    } else if (a == "--threads") {
      const std::optional<std::vector<int>> counts = tools::parse_int_list(value());
      if (!counts) return usage();
      threads = *counts;
    } else if (a == "--first") first = std::stoi(value());
    else if (a == "--last") last = std::stoi(value());
    else if (a == "--from") from = std::stoi(value());
    else if (a == "--stages") stages = true;
    else return usage();
  }
  if (seq_path.empty() || models.empty() || streams.empty() || threads.empty() || last < first) return usage();
  try {
    const KittiSequence seq = open_sequence(seq_path);
    last = std::min<int>(last, static_cast<int>(seq.size()) - 1);
    std::vector<Run> runs;
    for (const std::string& m : models)
      for (int t : threads)
        for (bool s : streams) {
          SegmenterConfig c;
          c.model_path = m;
          c.num_threads = t;
          c.stream = s;
          runs.push_back(Run{m, s, t, std::make_unique<Segmenter>(c), "", {}, {}, {}, {}, {}, {}, {}, {}});
        }
    // A model that cannot stream runs once per thread count (its stream flag means nothing).
    std::vector<Run> kept;
    for (Run& r : runs) {
      const bool can = Model(r.model).config().motion_net.streamable();
      if (!can && !r.stream && std::find(streams.begin(), streams.end(), true) != streams.end()) continue;
      char buf[160];
      std::snprintf(buf, sizeof buf, "%s %s %dT", r.seg->model_info().name.c_str(),
                    can ? (r.stream ? "stream" : "windowed") : "windowed", r.threads);
      r.label = buf;
      kept.push_back(std::move(r));
    }
    runs = std::move(kept);
    std::vector<PointsXYZI> scans;
    for (int k = first; k <= last; ++k) scans.push_back(read_scan(seq.scan_path(static_cast<size_t>(k))));
    const std::string load_before = tools::load_average();
    for (int k = first; k <= last; ++k)
      for (Run& r : runs) {
        const SegmentationResult res =
            r.seg->process(scans[static_cast<size_t>(k - first)], seq.pose(static_cast<size_t>(k)), seq.time(static_cast<size_t>(k)));
        if (k < from) continue;
        const StageTimings& t = res.timings;
        r.window.push_back(t.window);
        r.motion_net.push_back(t.motion_net);
        r.detector.push_back(t.detector);
        r.fusion.push_back(t.fusion);
        r.refinement.push_back(t.refinement);
        r.total.push_back(t.total);
        for (const auto& [name, ms] : res.network_stages) {
          if (!r.stages.count(name)) r.stage_order.push_back(name);
          r.stages[name].push_back(ms);
        }
      }
    std::printf("sequence %s, scans %d..%d timed (fed from %d), %d cores\n", seq_path.c_str(), from, last, first,
                static_cast<int>(std::thread::hardware_concurrency()));
    std::printf("load average before %s, after %s\n", load_before.c_str(), tools::load_average().c_str());
    std::printf("command: %s\n\n", command.c_str());
    std::printf("%-28s %15s %15s %15s %15s %15s %15s\n", "ms: median / p90", "window+input", "motion_net", "detector",
                "fusion", "refinement", "total");
    auto cell = [](const std::vector<double>& v) {
      char buf[32];
      std::snprintf(buf, sizeof buf, "%7.1f /%6.1f", quantile(v, 0.5), quantile(v, 0.9));
      return std::string(buf);
    };
    for (const Run& r : runs)
      std::printf("%-28s %15s %15s %15s %15s %15s %15s\n", r.label.c_str(), cell(r.window).c_str(),
                  cell(r.motion_net).c_str(), cell(r.detector).c_str(), cell(r.fusion).c_str(),
                  cell(r.refinement).c_str(), cell(r.total).c_str());
    if (stages)
      for (const Run& r : runs) {
        std::printf("\n%s, network stages (median ms):\n", r.label.c_str());
        for (const std::string& name : r.stage_order)
          std::printf("  %-32s %8.1f\n", name.c_str(), quantile(r.stages.at(name), 0.5));
      }
  } catch (const std::exception& e) {
    std::cerr << "bench_sequence: " << e.what() << "\n";
    return 1;
  }
  return 0;
}
