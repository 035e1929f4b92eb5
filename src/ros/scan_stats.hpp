// Counters and latencies of the nodelet, reported through diagnostic_updater. Every scan that
// arrives is counted once as received and, later, once as answered or dropped (with a reason),
// so received = answered + dropped + pending at any time. Thread-safe: the ROS callbacks and the
// processing thread both report here.
#pragma once

#include <array>
#include <chrono>
#include <cstddef>
#include <cstdint>
#include <mutex>
#include <optional>
#include <string>

#include <diagnostic_updater/DiagnosticStatusWrapper.h>

#include "insmos/segmenter.hpp"
#include "point_times.hpp"  // DeskewSkip

namespace insmos::ros1 {

enum class DropReason {
  kTfTimeout,       // its tf (odom_frame -> cloud frame at the stamp) did not come within tf_timeout
  kTfUnavailable,   // tf2_ros::MessageFilter gave up (queue full of scans waiting for tf, or failed)
  kTfTooOld,        // stamp older than the tf buffer (MessageFilter: OutTheBack)
  kTfLookupFailed,  // MessageFilter said ready but lookupTransform threw
  kMalformedCloud,  // unreadable layout, or an empty frame_id
  kOverloaded,      // the core was busy: a newer scan was answered instead (the scan joined the window)
  kCoreException,   // Segmenter::process threw
  kInvalidStamp,    // header.stamp is 0: tf would answer with its latest pose, not the scan's
  kInternalError,   // an unexpected exception in the node's own code (logged; a bug to report)
  kCount
};
const char* reason_name(DropReason reason);  // "tf_timeout", ... (diagnostic keys "dropped: <name>")

/// Milliseconds of one answered scan around the core's own stage timings.
struct ScanLatency {
  double tf_wait = 0;    // arrival -> tf available
  double queue = 0;      // tf available -> core starts
  double convert = 0;    // PointCloud2 -> PointsXYZI
  double deskew = 0;     // times, tf of the sweep's ends (waiting for it included), moving the points
  StageTimings core;     // the core's stages (total = Segmenter::process)
  double publish = 0;    // building and publishing the outputs
  double end_to_end = 0; // arrival -> outputs published
};

struct ScanSummary {
  std::size_t points = 0;
  std::size_t invalid_points = 0;
  std::size_t clamped_intensities = 0;  // outside [intensity_min, intensity_max]
  std::size_t moving_points = 0;
  std::size_t boxes = 0;
  std::size_t moving_boxes = 0;
  std::size_t boxes_below_min_score = 0;  // detected, not published (~min_box_score_*)
  int window_scans = 0;
  bool history_reset = false;
  bool deskewed = false;                      // ~deskew on and the scan was de-skewed
  std::optional<DeskewSkip> deskew_skipped;   // ~deskew on but the scan ran as it came, and why
  std::size_t points_without_time = 0;        // de-skewed scan: points whose time was unusable (left as they are)
};

class ScanStats {
 public:
  ScanStats();

  void received();
  void dropped(DropReason reason);
  void answered(const ScanLatency& latency, const ScanSummary& summary);
  /// An `overloaded` scan (already counted dropped) that joined the window unanswered
  /// (Segmenter::remember), so that the scans answered after it see a full window.
  void kept_in_window(bool history_reset);

  /// Fills a diagnostic status (counts since start, rates and mean/max latencies since the
  /// previous report) and starts a new report period.
  void report(diagnostic_updater::DiagnosticStatusWrapper& status);

  std::uint64_t received_count() const;
  std::uint64_t answered_count() const;
  std::uint64_t dropped_count(DropReason reason) const;

 private:
  struct Accumulator {
    double sum = 0, max = 0;
    std::uint64_t n = 0;
    void add(double value);
    double mean() const { return n ? sum / double(n) : 0.0; }
  };
  static constexpr std::size_t kReasons = static_cast<std::size_t>(DropReason::kCount);
  // Latencies reported, in this order, with these names.
  static constexpr std::size_t kLatencies = 12;
  static constexpr std::size_t kSkips = static_cast<std::size_t>(DeskewSkip::kCount);

  mutable std::mutex mutex_;
  std::uint64_t received_ = 0, answered_ = 0, kept_in_window_ = 0, history_resets_ = 0, clamped_intensities_ = 0;
  std::array<std::uint64_t, kReasons> dropped_{};
  std::uint64_t deskewed_ = 0, points_without_time_ = 0;
  std::array<std::uint64_t, kSkips> deskew_skipped_{};
  // Since the previous report.
  std::uint64_t period_received_ = 0, period_answered_ = 0, period_dropped_ = 0, period_deskew_skipped_ = 0;
  std::array<Accumulator, kLatencies> latency_{};
  // Since the start, for the two latencies that matter most to a user.
  Accumulator core_total_, end_to_end_;
  std::chrono::steady_clock::time_point period_start_;
  ScanSummary last_;
  double last_end_to_end_ = 0;
};

}  // namespace insmos::ros1
