// bench_network: per-stage timings of the C++ network on one window of a KITTI-layout sequence
// (docs/NETWORK_CPP.md).
//
//   bench_network --model M.json --sequence SEQ_DIR [--scan 19] [--threads 1,2] [--reps 3] [--prune on|off|on,off]
//
// --threads defaults to 1, 2, 4, … and the machine's core count.
//
// The window is the model's N scans ending at --scan, built by insmos::ScanWindow from the
// sequence's poses and times. Thread counts are interleaved rep by rep (a shared machine drifts);
// A streaming model (causal, odometry frame) runs its windowed pass here: streaming needs the
// scans before, so bench_sequence times it over a sequence. Every stage reports its minimum over the reps in wall time and in process CPU time (the work,
// all threads together: on a busy machine the wall time of one thread is inflated, its CPU time
// much less), the whole forward pass its minimum and median. Compare ratios within one run.
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <iostream>
#include <map>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include "insmos/kitti_io.hpp"
#include "insmos/model.hpp"
#include "insmos/network.hpp"
#include "insmos/scan_window.hpp"
#include "insmos/nn/thread_pool.hpp"
#include "bench_args.hpp"

using namespace insmos;

namespace {

/// A column: "2 thr" (pruned) or "2 full" (the whole window).
std::string run_label(int run) {
  char buf[32];
  std::snprintf(buf, sizeof buf, "%2d %s", std::abs(run), run > 0 ? "thr" : "full");
  return buf;
}

/// 1, 2, 4, … up to the machine's core count, and the core count itself (lever 6 of issue 15:
/// more threads must never be slower, so the default run shows every step up to all cores).
std::vector<int> default_threads() {
  const int cores = static_cast<int>(std::max(1u, std::thread::hardware_concurrency()));
  std::vector<int> out;
  for (int t = 1; t < cores; t *= 2) out.push_back(t);
  out.push_back(cores);
  return out;
}

int usage() {
  std::cerr << "usage: bench_network --model M.json --sequence SEQ_DIR [--scan 19] [--threads 1,2] [--reps 3] [--prune on|off|on,off]\n"
               "  (--threads defaults to 1, 2, 4, ... and the core count)\n";
  return 2;
}

}  // namespace

int main(int argc, char** argv) {
  std::string model_path, seq_path;
  int scan = 19, reps = 3;
  std::vector<bool> prune_modes{true};
  std::vector<int> threads = default_threads();
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    auto value = [&]() -> std::string {
      if (i + 1 >= argc) std::exit(usage());
      return argv[++i];
    };
    if (a == "--model") model_path = value();
    else if (a == "--sequence") seq_path = value();
    else if (a == "--scan") scan = std::stoi(value());
    else if (a == "--threads") {
      const std::optional<std::vector<int>> counts = tools::parse_int_list(value());
      if (!counts) return usage();
      threads = *counts;
    } else if (a == "--reps") reps = std::stoi(value());
    else if (a == "--prune") {  // MotionNet pruned, unpruned, or both interleaved
      const std::optional<std::vector<bool>> modes = tools::parse_on_off(value());
      if (!modes) return usage();
      prune_modes = *modes;
    }
    else return usage();
  }
  if (model_path.empty() || seq_path.empty() || threads.empty() || prune_modes.empty() || reps < 1) return usage();
  // a run: +threads pruned, −threads the full window (MotionNet unpruned), interleaved rep by rep
  std::vector<int> runs;
  for (int t : threads)
    for (bool p : prune_modes) runs.push_back(p ? t : -t);
  try {
    const Model model(model_path);
    const KittiSequence seq = open_sequence(seq_path);
    if (scan < 0 || static_cast<size_t>(scan) >= seq.size()) throw std::runtime_error("--scan beyond the sequence");
    const ModelInfo& info = model.info();
    ScanWindow sw(info.window, model.config().motion_net.odometry_voxel());
    for (int i = std::max(0, scan - 2 * info.window.n_scans); i <= scan; ++i)
      sw.push(read_scan(seq.scan_path(static_cast<size_t>(i))), seq.pose(static_cast<size_t>(i)), seq.time(static_cast<size_t>(i)));
    const Window window = sw.window();
    {
      const NetworkInput in = make_network_input(window, model.config().motion_net.voxel_size);
      std::printf("model %s (%s), window of scan %d: %d scans, %ld points, %ld current, %zu 4D voxels\n",
                  model_path.c_str(), info.name.c_str(), scan, window.scans, static_cast<long>(window.points.rows()),
                  static_cast<long>(window.n_current), in.coords4d.size() / 4);
    }
    // threads -> stage -> minimum over the reps, of wall and of process CPU time
    std::map<int, std::map<std::string, double>> wall, cpu;
    std::map<int, std::vector<double>> totals, cpu_totals;
    std::vector<std::string> order;
    size_t boxes = 0;
    for (int t : runs) {  // warm-up: page faults, scratch buffers
      ThreadPool pool(std::abs(t));
      Network net(model, &pool);
      net.set_pruning(t > 0);
      net.set_streaming(false);  // one window: the windowed pass (bench_sequence times streaming)
      net.forward(window);
    }
    auto keep_min = [](std::map<std::string, double>& m, const std::string& k, double v) {
      auto it = m.find(k);
      if (it == m.end() || v < it->second) m[k] = v;
    };
    for (int r = 0; r < reps; ++r)
      for (int t : runs) {
        ThreadPool pool(std::abs(t));
        Network net(model, &pool);
        net.set_pruning(t > 0);
        net.set_streaming(false);
        const auto t0 = std::chrono::steady_clock::now();
        const NetworkOutput out = net.forward(window);
        totals[t].push_back(std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count());
        double c = 0;
        for (const auto& st : out.stage_cpu_ms) c += st.second;
        cpu_totals[t].push_back(c);
        boxes = out.boxes.size();
        for (const auto& [name, ms] : out.stage_ms) {
          if (std::find(order.begin(), order.end(), name) == order.end()) order.push_back(name);
          keep_min(wall[t], name, ms);
        }
        for (const auto& [name, ms] : out.stage_cpu_ms) keep_min(cpu[t], name, ms);
      }
    std::printf("%zu boxes; milliseconds, minimum over %d reps (wall: steady clock; cpu: process CPU time, all threads)\n",
                boxes, reps);
    std::printf("%-28s", "stage");
    for (int t : runs) std::printf("  wall %s", run_label(t).c_str());
    if (runs.size() >= 2) std::printf("  wall %s/%s", run_label(runs[0]).c_str(), run_label(runs[1]).c_str());
    for (int t : runs) std::printf("   cpu %s", run_label(t).c_str());
    std::printf("\n");
    auto row = [&](const std::string& name, const std::map<int, double>& w, const std::map<int, double>& c) {
      std::printf("%-28s", name.c_str());
      for (int t : runs) std::printf(" %12.1f", w.at(t));
      if (runs.size() >= 2) std::printf(" %9.2f", w.at(runs[1]) > 0 ? w.at(runs[0]) / w.at(runs[1]) : 0.0);
      for (int t : runs) std::printf(" %12.1f", c.at(t));
      std::printf("\n");
    };
    std::vector<std::string> group_order;
    std::map<std::string, std::map<int, double>> gw, gc;
    for (const std::string& name : order) {
      std::map<int, double> w, c;
      for (int t : runs) {
        w[t] = wall[t][name];
        c[t] = cpu[t][name];
      }
      row(name, w, c);
      const std::string g = name.substr(0, name.find('.'));
      if (std::find(group_order.begin(), group_order.end(), g) == group_order.end()) group_order.push_back(g);
      for (int t : runs) {
        gw[g][t] += w[t];
        gc[g][t] += c[t];
      }
    }
    std::printf("\n");
    std::map<int, double> sw_, sc_;
    for (const std::string& g : group_order) {
      row("sum " + g, gw[g], gc[g]);
      for (int t : runs) {
        sw_[t] += gw[g][t];
        sc_[t] += gc[g][t];
      }
    }
    row("sum of stage minima", sw_, sc_);
    std::map<int, double> tmin, tmed, cmin, cmed;
    for (int t : runs) {
      std::vector<double> v = totals[t], c = cpu_totals[t];
      std::sort(v.begin(), v.end());
      std::sort(c.begin(), c.end());
      tmin[t] = v.front();
      tmed[t] = v[v.size() / 2];
      cmin[t] = c.front();
      cmed[t] = c[c.size() / 2];
    }
    row("forward (min)", tmin, cmin);
    row("forward (median)", tmed, cmed);
  } catch (const std::exception& e) {
    std::cerr << "bench_network: " << e.what() << "\n";
    return 2;
  }
  return 0;
}
