// insmos_offline: runs the C++ core scan by scan over a SemanticKITTI-layout sequence and writes
// the same outputs as `python training/train.py predict` (training/insmos_train/predict.py):
//
//   OUT/predictions/NNNNNN.label   9 static, 251 moving (every input point, in input order)
//   OUT/boxes/NNNNNN.txt           boxes with their moving state (data/boxes.py format)
//   OUT/timing.json                per-stage milliseconds per scan, and their medians
//   NET/predictions/NNNNNN.label   with --network-out NET: the labels before refinement, from
//                                  the same pass (what --no-refine would give)
//
// Usage (docs/OFFLINE.md):
//   insmos_offline --model models/X.json --sequence SEQDIR --out OUTDIR [--threads N]
//                  [--first A] [--last B] [--no-refine] [--no-prune] [--no-stream] [--network-out NET] [--n-scans N]
//                  [--refinement NAME=VALUE]... [--min-box-score CLASS=VALUE]...
//                  [--answer-every K] [--progress-every K] [--quiet]
//
// Exit codes: 0 done, 1 failure while running, 2 bad arguments, model or sequence.
#include <unistd.h>

#include <algorithm>
#include <iostream>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <exception>
#include <fstream>
#include <memory>
#include <optional>
#include <stdexcept>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "insmos/kitti_io.hpp"
#include "insmos/segmenter.hpp"

using namespace insmos;
namespace fs = std::filesystem;

namespace {

const char* kUsage =
    "usage: insmos_offline --model NAME.json --sequence SEQDIR --out OUTDIR [--threads N]\n"
    "                      [--first A] [--last B] [--no-refine] [--no-prune] [--no-stream] [--network-out NET]\n"
    "                      [--n-scans N] [--refinement NAME=VALUE]... [--min-box-score CLASS=VALUE]...\n"
    "                      [--answer-every K] [--progress-every K] [--quiet]\n"
    "\n"
    "Runs the InsMOS C++ core over the scans A..B (default: all) of a SemanticKITTI-layout\n"
    "sequence folder (velodyne/, poses.txt [+ calib.txt], times.txt) and writes\n"
    "OUTDIR/predictions/NNNNNN.label (9 static, 251 moving), OUTDIR/boxes/NNNNNN.txt and\n"
    "OUTDIR/timing.json, like `python training/train.py predict`.\n"
    "\n"
    "  --threads N         threads of the core (default 1; results do not depend on it)\n"
    "  --first A, --last B scan indices (into the sorted velodyne/*.bin), inclusive\n"
    "  --no-refine         skip the instance-based refinement\n"
  "  --no-prune          compute MotionNet on the whole window (same labels, slower: for checks)\n"
  "  --no-stream         a streaming model (causal, odometry frame) runs the windowed pass per scan\n"
  "                      (same labels on regularly timed scans, slower: for checks)\n"
    "  --network-out NET   also write NET/predictions/NNNNNN.label: the labels before\n"
    "                      refinement, from the same pass\n"
    "  --n-scans N         window length (default: the model's)\n"
    "  --refinement NAME=VALUE\n"
    "                      a refinement threshold over the model's (alpha0, beta0, theta1, ...:\n"
    "                      include/insmos/refinement_parameters.def; range-checked)\n"
    "  --min-box-score CLASS=VALUE\n"
    "                      write only boxes of CLASS (Car, Pedestrian, Cyclist) scoring at least\n"
    "                      VALUE in [0, 1], over the model's detector.min_box_score (CLASS=0: all)\n"
    "  --answer-every K    answer only scans A, A+K, A+2K, ...; the others join the window\n"
    "                      unanswered (Segmenter::remember), as in the node when it cannot keep\n"
    "                      up with its sensor; only the answered scans are written (default 1)\n"
    "  --progress-every K  without a terminal, a progress line every K scans (default 10)\n"
    "  --quiet             no progress output\n";

struct UsageError : std::runtime_error {
  using std::runtime_error::runtime_error;
};

struct Args {
  std::string model, sequence, out;
  int threads = 1;
  std::optional<long> first, last;
  bool refine = true;
  bool prune = true;
  bool stream = SegmenterConfig{}.stream;
  std::string network_out;
  std::optional<int> n_scans;
  RefinementOverrides refinement;
  MinBoxScoreOverrides min_box_score;
  int answer_every = 1;
  int progress_every = 10;
  bool quiet = false;
};

long parse_long(const std::string& flag, const std::string& value) {
  try {
    std::size_t used = 0;
    const long v = std::stol(value, &used);
    if (used != value.size()) throw std::invalid_argument("trailing characters");
    return v;
  } catch (const std::exception&) {
    throw UsageError(flag + " expects an integer, got '" + value + "'");
  }
}

// "NAME=VALUE" of --refinement and --min-box-score.
std::pair<std::string, double> parse_setting(const std::string& flag, const std::string& setting) {
  const std::size_t eq = setting.find('=');
  if (eq == std::string::npos) throw UsageError(flag + " expects NAME=VALUE, got '" + setting + "'");
  const std::string name = setting.substr(0, eq), number = setting.substr(eq + 1);
  try {
    std::size_t used = 0;
    const double v = std::stod(number, &used);
    if (used != number.size()) throw std::invalid_argument("trailing characters");
    return {name, v};
  } catch (const std::exception&) {
    throw UsageError(flag + " " + name + " expects a number, got '" + number + "'");
  }
}

Args parse_args(int argc, char** argv) {
  Args a;
  for (int i = 1; i < argc; ++i) {
    const std::string arg = argv[i];
    auto value = [&]() -> std::string {
      if (i + 1 >= argc) throw UsageError(arg + " needs a value");
      return argv[++i];
    };
    if (arg == "-h" || arg == "--help") {
      std::fputs(kUsage, stdout);
      std::exit(0);
    } else if (arg == "--model") {
      a.model = value();
    } else if (arg == "--sequence") {
      a.sequence = value();
    } else if (arg == "--out") {
      a.out = value();
    } else if (arg == "--threads") {
      a.threads = static_cast<int>(parse_long(arg, value()));
      if (a.threads < 1) throw UsageError("--threads must be >= 1");
    } else if (arg == "--first") {
      a.first = parse_long(arg, value());
    } else if (arg == "--last") {
      a.last = parse_long(arg, value());
    } else if (arg == "--no-refine") {
      a.refine = false;
    } else if (arg == "--no-prune") {
      a.prune = false;
    } else if (arg == "--no-stream") {
      a.stream = false;
    } else if (arg == "--network-out") {
      a.network_out = value();
    } else if (arg == "--n-scans") {
      a.n_scans = static_cast<int>(parse_long(arg, value()));
      if (*a.n_scans < 1) throw UsageError("--n-scans must be >= 1");
    } else if (arg == "--refinement") {
      const auto [name, number] = parse_setting(arg, value());
      a.refinement[name] = number;
      try {
        apply_overrides(a.refinement, RefinementConfig{});  // the name and the range, before the model loads
      } catch (const std::invalid_argument& e) {
        throw UsageError(std::string("--refinement ") + e.what());
      }
    } else if (arg == "--min-box-score") {
      const auto [name, number] = parse_setting(arg, value());
      const std::optional<ObjectClass> cls = parse_class(name);
      if (!cls) throw UsageError("--min-box-score: unknown class '" + name + "' (Car, Pedestrian, Cyclist)");
      a.min_box_score[static_cast<std::size_t>(*cls)] = number;
      try {
        apply_min_box_score(a.min_box_score, MinBoxScore{});  // the range, before the model loads
      } catch (const std::invalid_argument& e) {
        throw UsageError(std::string("--min-box-score ") + e.what());
      }
    } else if (arg == "--answer-every") {
      a.answer_every = static_cast<int>(parse_long(arg, value()));
      if (a.answer_every < 1) throw UsageError("--answer-every must be >= 1");
    } else if (arg == "--progress-every") {
      a.progress_every = static_cast<int>(parse_long(arg, value()));
      if (a.progress_every < 1) throw UsageError("--progress-every must be >= 1");
    } else if (arg == "--quiet") {
      a.quiet = true;
    } else {
      throw UsageError("unknown argument '" + arg + "'");
    }
  }
  if (a.model.empty()) throw UsageError("--model is required");
  if (a.sequence.empty()) throw UsageError("--sequence is required");
  if (a.out.empty()) throw UsageError("--out is required");
  return a;
}

double median(std::vector<double> v) {
  if (v.empty()) return 0.0;
  std::sort(v.begin(), v.end());
  const std::size_t n = v.size();
  return n % 2 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);  // np.median
}

double round3(double v) { return std::round(v * 1000.0) / 1000.0; }

// Progress: a bar redrawn in place on a terminal, else a line every K scans.
class Progress {
 public:
  Progress(std::size_t total, int every, bool quiet, std::string name)
      : total_(total), every_(every), quiet_(quiet), tty_(::isatty(STDERR_FILENO) != 0), name_(std::move(name)) {}

  void update(std::size_t done, const std::string& frame, double ms, double median_ms) {
    if (quiet_) return;
    if (tty_) {
      const int width = 30;
      const int filled = total_ ? static_cast<int>(width * done / total_) : width;
      std::fprintf(stderr, "\rinsmos_offline %s [%.*s%*s] %zu/%zu scans, %s %.1f ms (median %.1f)   ", name_.c_str(),
                   filled, "##############################", width - filled, "", done, total_, frame.c_str(), ms,
                   median_ms);
      if (done == total_) std::fputc('\n', stderr);
      std::fflush(stderr);
    } else if (done % static_cast<std::size_t>(every_) == 0 || done == total_) {
      std::fprintf(stderr, "insmos_offline %s: %zu/%zu scans, scan %s %.1f ms, median %.1f ms\n", name_.c_str(), done,
                   total_, frame.c_str(), ms, median_ms);
      std::fflush(stderr);
    }
  }

 private:
  std::size_t total_;
  int every_;
  bool quiet_, tty_;
  std::string name_;
};

int run(const Args& args) {
  // ---- the sequence and the model: problems here are exit code 2
  KittiSequence seq;
  std::unique_ptr<Segmenter> segmenter;
  long first = 0, last = 0;
  try {
    seq = open_sequence(args.sequence);
    if (!seq.has_poses()) {
      throw FileError("\"" + args.sequence + "\": no poses.txt (the window needs the sensor poses)");
    }
    first = args.first.value_or(0);
    last = std::min<long>(args.last.value_or(static_cast<long>(seq.size()) - 1), static_cast<long>(seq.size()) - 1);
    if (first < 0 || first >= static_cast<long>(seq.size())) {
      throw UsageError("--first " + std::to_string(first) + " is outside the sequence's " +
                       std::to_string(seq.size()) + " scans");
    }
  } catch (const UsageError&) {
    throw;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "insmos_offline: bad sequence: %s\n", e.what());
    return 2;
  }
  try {
    SegmenterConfig config;
    config.model_path = args.model;
    config.num_threads = args.threads;
    config.refine = args.refine;
    config.prune = args.prune;
    config.stream = args.stream;
    config.n_scans = args.n_scans;
    config.refinement = args.refinement;
    config.min_box_score = args.min_box_score;
    segmenter = std::make_unique<Segmenter>(config);
  } catch (const std::exception& e) {
    std::fprintf(stderr, "insmos_offline: bad model: %s\n", e.what());
    return 2;
  }

  const fs::path out_dir(args.out);
  try {
    fs::create_directories(out_dir / "predictions");
    fs::create_directories(out_dir / "boxes");
    if (!args.network_out.empty()) fs::create_directories(fs::path(args.network_out) / "predictions");
  } catch (const std::exception& e) {
    std::fprintf(stderr, "insmos_offline: cannot create %s: %s\n", out_dir.c_str(), e.what());
    return 2;
  }

  // ---- the scans
  const std::size_t total =
      last >= first ? static_cast<std::size_t>((last - first) / args.answer_every + 1) : 0;  // answered
  Progress progress(total, args.progress_every, args.quiet, seq.dir.filename().string());
  nlohmann::ordered_json scans = nlohmann::ordered_json::array();
  std::vector<double> window_ms, motion_ms, detector_ms, fusion_ms, network_ms, refinement_ms, total_ms, read_ms;
  std::vector<double> remember_ms;  // --answer-every: the scans that joined the window unanswered
  std::size_t done = 0;
  for (long i = first; i <= last; ++i) {
    const std::size_t k = static_cast<std::size_t>(i);
    const auto t_read = std::chrono::steady_clock::now();
    const PointsXYZI points = read_scan(seq.scan_path(k));
    read_ms.push_back(std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t_read).count());
    if ((i - first) % args.answer_every != 0) {
      remember_ms.push_back(segmenter->remember(points, seq.pose(k), seq.time(k)).ms);
      continue;
    }
    const SegmentationResult r = segmenter->process(points, seq.pose(k), seq.time(k));
    if (r.intensity_divisor_decided && *r.intensity_divisor_decided != 1.0f)
      std::cerr << "insmos_offline: the intensities run up to " << *r.intensity_divisor_decided
                << ": divided by it (the model reads [0, 1])\n";
    const std::string& frame = seq.frames[k];
    write_prediction(out_dir / "predictions" / (frame + ".label"), r.moving);
    if (!args.network_out.empty())
      write_prediction(fs::path(args.network_out) / "predictions" / (frame + ".label"), r.network_moving);
    write_boxes(out_dir / "boxes" / (frame + ".txt"), r.boxes);
    const StageTimings& t = r.timings;
    window_ms.push_back(t.window), motion_ms.push_back(t.motion_net), detector_ms.push_back(t.detector);
    fusion_ms.push_back(t.fusion), network_ms.push_back(t.network()), refinement_ms.push_back(t.refinement);
    total_ms.push_back(t.total);
    nlohmann::ordered_json stages = nlohmann::ordered_json::object();
    for (const auto& [name, ms] : r.network_stages) stages[name] = round3(ms);
    scans.push_back({{"frame", frame},
                     {"points", r.moving.size()},
                     {"dropped_points", r.invalid_points},
                     {"window_scans", r.window_scans},
                     {"boxes", r.boxes.size()},
                     {"history_reset", r.history_reset},
                     {"window", round3(t.window)},
                     {"network_input", round3(t.network_input)},
                     {"motion_net", round3(t.motion_net)},
                     {"detector", round3(t.detector)},
                     {"fusion", round3(t.fusion)},
                     {"network", round3(t.network())},
                     {"refinement", round3(t.refinement)},
                     {"total", round3(t.total)},
                     {"network_stages", stages}});
    ++done;
    progress.update(done, frame, t.total, median(total_ms));
  }

  nlohmann::ordered_json medians = {{"window", round3(median(window_ms))},
                                    {"motion_net", round3(median(motion_ms))},
                                    {"detector", round3(median(detector_ms))},
                                    {"fusion", round3(median(fusion_ms))},
                                    {"network", round3(median(network_ms))},
                                    {"refinement", round3(median(refinement_ms))},
                                    {"total", round3(median(total_ms))},
                                    {"read_scan", round3(median(read_ms))}};
  if (!remember_ms.empty()) medians["remember"] = round3(median(remember_ms));
  nlohmann::ordered_json summary = {{"implementation", "c++"},
                            {"model", args.model},
                            {"sequence", args.sequence},
                            {"refine", args.refine},
                            {"answer_every", args.answer_every},
                            {"threads", segmenter->num_threads()},
                            {"n_scans", segmenter->n_scans()},
                            {"scans", scans},
                            {"median_ms", total ? medians : nlohmann::ordered_json(nullptr)},
                            {"median_total_ms", total ? nlohmann::ordered_json(median(total_ms)) : nlohmann::ordered_json(nullptr)}};
  {
    const fs::path path = out_dir / "timing.json";
    std::ofstream out(path);
    out << summary.dump(1) << "\n";
    if (!out) throw FileError("cannot write " + path.string());
  }
  std::printf("wrote %zu scans to %s; median %.1f ms a scan\n", done, args.out.c_str(), median(total_ms));
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  Args args;
  try {
    args = parse_args(argc, argv);
  } catch (const UsageError& e) {
    std::fprintf(stderr, "insmos_offline: %s\n\n%s", e.what(), kUsage);
    return 2;
  }
  try {
    return run(args);
  } catch (const UsageError& e) {
    std::fprintf(stderr, "insmos_offline: %s\n", e.what());
    return 2;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "insmos_offline: error: %s\n", e.what());
    return 1;
  }
}
