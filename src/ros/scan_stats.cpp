#include "scan_stats.hpp"

#include <diagnostic_msgs/DiagnosticStatus.h>

namespace insmos::ros1 {
namespace {

constexpr const char* kLatencyNames[] = {
    "tf wait", "queue wait", "convert", "deskew", "core window", "core motion_net", "core detector",
    "core fusion", "core refinement", "core total", "publish", "end to end"};

std::array<double, std::size(kLatencyNames)> latency_values(const ScanLatency& l) {
  return {l.tf_wait, l.queue, l.convert, l.deskew, l.core.window, l.core.motion_net, l.core.detector,
          l.core.fusion, l.core.refinement, l.core.total, l.publish, l.end_to_end};
}

}  // namespace

const char* reason_name(DropReason reason) {
  switch (reason) {
    case DropReason::kTfTimeout: return "tf_timeout";
    case DropReason::kTfUnavailable: return "tf_unavailable";
    case DropReason::kTfTooOld: return "tf_too_old";
    case DropReason::kTfLookupFailed: return "tf_lookup_failed";
    case DropReason::kMalformedCloud: return "malformed_cloud";
    case DropReason::kOverloaded: return "overloaded";
    case DropReason::kCoreException: return "core_exception";
    case DropReason::kInvalidStamp: return "invalid_stamp";
    case DropReason::kInternalError: return "internal_error";
    default: return "unknown";
  }
}

void ScanStats::Accumulator::add(double value) {
  sum += value;
  max = n ? std::max(max, value) : value;
  ++n;
}

ScanStats::ScanStats() : period_start_(std::chrono::steady_clock::now()) {
  static_assert(std::size(kLatencyNames) == kLatencies);
}

void ScanStats::received() {
  std::lock_guard<std::mutex> lock(mutex_);
  ++received_;
  ++period_received_;
}

void ScanStats::dropped(DropReason reason) {
  std::lock_guard<std::mutex> lock(mutex_);
  ++dropped_[static_cast<std::size_t>(reason)];
  ++period_dropped_;
}

void ScanStats::kept_in_window(bool history_reset) {
  std::lock_guard<std::mutex> lock(mutex_);
  ++kept_in_window_;
  history_resets_ += history_reset;
}

void ScanStats::answered(const ScanLatency& latency, const ScanSummary& summary) {
  std::lock_guard<std::mutex> lock(mutex_);
  ++answered_;
  ++period_answered_;
  history_resets_ += summary.history_reset;
  clamped_intensities_ += summary.clamped_intensities;
  deskewed_ += summary.deskewed;
  points_without_time_ += summary.points_without_time;
  if (summary.deskew_skipped) {
    ++deskew_skipped_[static_cast<std::size_t>(*summary.deskew_skipped)];
    ++period_deskew_skipped_;
  }
  const auto values = latency_values(latency);
  for (std::size_t k = 0; k < kLatencies; ++k) latency_[k].add(values[k]);
  core_total_.add(latency.core.total);
  end_to_end_.add(latency.end_to_end);
  last_ = summary;
  last_end_to_end_ = latency.end_to_end;
}

void ScanStats::report(diagnostic_updater::DiagnosticStatusWrapper& status) {
  std::lock_guard<std::mutex> lock(mutex_);
  const auto now = std::chrono::steady_clock::now();
  const double period = std::chrono::duration<double>(now - period_start_).count();
  std::uint64_t dropped_total = 0;
  for (auto d : dropped_) dropped_total += d;
  const std::uint64_t pending = received_ - answered_ - dropped_total;

  if (period_dropped_ > 0) {
    status.summaryf(diagnostic_msgs::DiagnosticStatus::WARN, "%lu scans dropped in the last %.1f s",
                    static_cast<unsigned long>(period_dropped_), period);
  } else if (period_deskew_skipped_ > 0) {
    status.summaryf(diagnostic_msgs::DiagnosticStatus::WARN, "%lu scans not de-skewed in the last %.1f s",
                    static_cast<unsigned long>(period_deskew_skipped_), period);
  } else if (received_ == 0) {
    status.summary(diagnostic_msgs::DiagnosticStatus::OK, "waiting for clouds");
  } else {
    status.summaryf(diagnostic_msgs::DiagnosticStatus::OK, "%lu scans answered, last in %.1f ms",
                    static_cast<unsigned long>(answered_), last_end_to_end_);
  }

  status.add("scans received", received_);
  status.add("scans answered", answered_);
  status.add("scans dropped", dropped_total);
  status.add("scans pending", pending);
  for (std::size_t k = 0; k < kReasons; ++k) {
    status.add(std::string("dropped: ") + reason_name(static_cast<DropReason>(k)), dropped_[k]);
  }
  status.add("overloaded scans kept in the window", kept_in_window_);
  status.add("history resets", history_resets_);
  status.add("intensities clamped", clamped_intensities_);
  status.add("scans deskewed", deskewed_);
  for (std::size_t k = 0; k < kSkips; ++k) {
    status.add(std::string("deskew skipped: ") + skip_name(static_cast<DeskewSkip>(k)), deskew_skipped_[k]);
  }
  status.add("deskew points without time", points_without_time_);
  status.addf("input rate (Hz)", "%.2f", period > 0 ? double(period_received_) / period : 0.0);
  status.addf("output rate (Hz)", "%.2f", period > 0 ? double(period_answered_) / period : 0.0);
  for (std::size_t k = 0; k < kLatencies; ++k) {
    status.addf(std::string("latency ") + kLatencyNames[k] + " (ms, mean/max)", "%.2f / %.2f",
                latency_[k].mean(), latency_[k].max);
  }
  status.addf("latency core total since start (ms, mean/max)", "%.2f / %.2f", core_total_.mean(), core_total_.max);
  status.addf("latency end to end since start (ms, mean/max)", "%.2f / %.2f", end_to_end_.mean(), end_to_end_.max);
  status.add("last scan points", last_.points);
  status.add("last scan invalid points", last_.invalid_points);
  status.add("last scan intensities clamped", last_.clamped_intensities);
  status.add("last scan moving points", last_.moving_points);
  status.add("last scan boxes", last_.boxes);
  status.add("last scan moving boxes", last_.moving_boxes);
  status.add("last scan boxes below min_box_score", last_.boxes_below_min_score);
  status.add("last scan window scans", last_.window_scans);

  period_start_ = now;
  period_received_ = period_answered_ = period_dropped_ = period_deskew_skipped_ = 0;
  latency_ = {};
}

std::uint64_t ScanStats::received_count() const {
  std::lock_guard<std::mutex> lock(mutex_);
  return received_;
}
std::uint64_t ScanStats::answered_count() const {
  std::lock_guard<std::mutex> lock(mutex_);
  return answered_;
}
std::uint64_t ScanStats::dropped_count(DropReason reason) const {
  std::lock_guard<std::mutex> lock(mutex_);
  return dropped_[static_cast<std::size_t>(reason)];
}

}  // namespace insmos::ros1
