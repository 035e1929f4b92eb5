#include "insmos_nodelet.hpp"

#include <algorithm>
#include <cstdio>
#include <exception>
#include <stdexcept>

#include <boost/make_shared.hpp>
#include <pluginlib/class_list_macros.hpp>
#include <ros/package.h>
#include <tf2_eigen/tf2_eigen.h>
#include <visualization_msgs/MarkerArray.h>

#include "box_outputs.hpp"
#include "refinement_params.hpp"

namespace insmos::ros1 {
namespace {

double ms_between(std::chrono::steady_clock::time_point a, std::chrono::steady_clock::time_point b) {
  return std::chrono::duration<double, std::milli>(b - a).count();
}

std::string default_model_path() {
  const std::string share = ros::package::getPath("insmos");
  return share.empty() ? std::string() : share + "/models/default.json";
}

}  // namespace

template <typename Body>
void InsMOSNodelet::contained(const char* where, const sensor_msgs::PointCloud2* scan, Body&& body) {
  std::string what;
  try {
    body();
    return;
  } catch (const std::exception& e) {
    what = e.what();
  } catch (...) {
    what = "an exception of unknown type";
  }
  if (scan) {
    drop(ros1::DropReason::kInternalError, *scan, std::string(where) + ": " + what);
  } else {
    NODELET_ERROR_THROTTLE(1.0, "%s: unexpected exception (please report): %s", where, what.c_str());
  }
}

InsMOSNodelet::InsMOSNodelet() = default;

InsMOSNodelet::~InsMOSNodelet() {
  {
    std::lock_guard<std::mutex> lock(jobs_mutex_);
    stopping_ = true;
  }
  jobs_changed_.notify_all();
  if (processing_thread_.joinable()) processing_thread_.join();
}

void InsMOSNodelet::onInit() {
  // Nothing may leave onInit but a std::exception, after a clear FATAL and with everything
  // started so far stopped: the manager (nodelet::Loader) then unloads this nodelet alone and the
  // others in the manager go on. Anything else (or a half-built nodelet) would take them down.
  try {
    start();
  } catch (const std::exception& e) {
    NODELET_FATAL("not started: %s", e.what());
    shut_down();
    throw std::runtime_error(std::string("insmos: ") + e.what());
  } catch (...) {
    NODELET_FATAL("not started: an unknown exception");
    shut_down();
    throw std::runtime_error("insmos: an unknown exception in onInit");
  }
}

void InsMOSNodelet::start() {
  // Parameters: the whole private namespace at once, translated and checked in one place.
  XmlRpc::XmlRpcValue params;
  getPrivateNodeHandle().getParam(getPrivateNodeHandle().getNamespace(), params);
  try {
    settings_ = ros1::read_settings(params, default_model_path());
  } catch (const ros1::ParameterError& e) {
    throw std::runtime_error(std::string("bad parameter ") + e.what());
  }
  for (const std::string& name : settings_.unknown) {
    NODELET_WARN("unknown parameter ~%s is ignored (see docs/ROS.md for the parameters)", name.c_str());
  }
  load_model();
  start_reconfigure();
  processing_thread_ = std::thread(&InsMOSNodelet::processing_loop, this);
  start_ros_io();
}

// After a failed start: stops what was started, users of a part before the part (the tf filter
// before the buffer, the timers before what they call, the processing thread first).
void InsMOSNodelet::shut_down() {
  {
    std::lock_guard<std::mutex> lock(jobs_mutex_);
    stopping_ = true;
  }
  jobs_changed_.notify_all();
  if (processing_thread_.joinable()) processing_thread_.join();
  cloud_sub_.unsubscribe();
  tf_timeout_timer_.stop();
  diagnostics_timer_.stop();
  tf_filter_.reset();
  tf_listener_.reset();
  tf_buffer_.reset();
  reconfigure_.reset();
  diagnostics_.reset();
  for (ros::Publisher* pub : {&moving_points_pub_, &static_points_pub_, &labeled_points_pub_, &boxes_pub_,
                              &moving_boxes_pub_, &static_boxes_pub_, &markers_pub_}) {
    pub->shutdown();
  }
  segmenter_.reset();
}

void InsMOSNodelet::load_model() {
  const std::string& path = settings_.segmenter.model_path;
  try {
    segmenter_ = std::make_unique<Segmenter>(settings_.segmenter);  // the ~thresholds over the model's
    live_in_use_ = ros1::LiveSettings{segmenter_->refinement(), segmenter_->min_box_score()};
  } catch (const std::exception& e) {
    throw std::runtime_error("cannot load the model ~model = '" + path + "': " + e.what());
  }
  overrun_kept_ = static_cast<std::size_t>(std::max(0, segmenter_->n_scans() - 1));
  const ModelInfo& info = segmenter_->model_info();
  NODELET_INFO("model '%s' (%s): window of %d scans every %.3f s, decision %s, refinement %s, %d threads, "
               "boxes published from score (Car Pedestrian Cyclist) %s",
               info.path.c_str(), info.name.c_str(), settings_.segmenter.n_scans.value_or(info.window.n_scans),
               info.window.delta_t, describe(info.decision).c_str(), settings_.segmenter.refine ? "on" : "off",
               settings_.segmenter.num_threads, ros1::min_box_score_text(segmenter_->min_box_score()).c_str());
}

void InsMOSNodelet::start_reconfigure() {
  // The server starts from the .cfg defaults (or the ~parameters); replace them with the values
  // in effect, which may be the model's, before the first callback.
  reconfigure_ = std::make_unique<dynamic_reconfigure::Server<InsMOSConfig>>(reconfigure_mutex_,
                                                                             getPrivateNodeHandle());
  InsMOSConfig current = ros1::to_reconfigure(live_in_use_);
  reconfigure_->updateConfig(current);
  reconfigure_->setCallback(
      [this](InsMOSConfig& config, std::uint32_t level) { on_reconfigure(config, level); });
}

void InsMOSNodelet::start_ros_io() {
  ros::NodeHandle& nh = getNodeHandle();
  ros::NodeHandle& pnh = getPrivateNodeHandle();
  const ros1::NodeOptions& options = settings_.node;
  // ~queue_size bounds the scans waiting for the core. Scans waiting for tf (and the clouds in
  // roscpp's subscriber queue, whose drops nobody could count) get at least 10 places: a scan
  // that timed out stays inside the MessageFilter until pushed out, and must not push out a
  // scan that is still within its tf_timeout.
  const std::uint32_t waiting_capacity = std::max<std::uint32_t>(options.queue_size, 10);

  moving_points_pub_ = pnh.advertise<sensor_msgs::PointCloud2>("moving_points", 2);
  static_points_pub_ = pnh.advertise<sensor_msgs::PointCloud2>("static_points", 2);
  labeled_points_pub_ = pnh.advertise<sensor_msgs::PointCloud2>("labeled_points", 2);
  boxes_pub_ = pnh.advertise<ros1::BoundingBoxArrayMsg>("boxes", 2);
  moving_boxes_pub_ = pnh.advertise<ros1::BoundingBoxArrayMsg>("moving_boxes", 2);
  static_boxes_pub_ = pnh.advertise<ros1::BoundingBoxArrayMsg>("static_boxes", 2);
  markers_pub_ = pnh.advertise<visualization_msgs::MarkerArray>("markers", 2);

  diagnostics_ = std::make_unique<diagnostic_updater::Updater>(nh, pnh, getName());
  diagnostics_->setHardwareID("insmos");
  diagnostics_->add("InsMOS", [this](diagnostic_updater::DiagnosticStatusWrapper& status) {
    contained("diagnostics", nullptr, [&] { report(status); });
  });
  // Wall time: under use_sim_time a paused bag must not silence the diagnostics.
  diagnostics_timer_ = nh.createWallTimer(
      ros::WallDuration(options.diagnostic_period),
      [this](const ros::WallTimerEvent&) { contained("diagnostics", nullptr, [&] { diagnostics_->force_update(); }); });

  tf_buffer_ = std::make_unique<tf2_ros::Buffer>();
  tf_listener_ = std::make_unique<tf2_ros::TransformListener>(*tf_buffer_, nh);
  tf_filter_ = std::make_unique<tf2_ros::MessageFilter<sensor_msgs::PointCloud2>>(
      *tf_buffer_, options.odom_frame, waiting_capacity, nh);
  tf_filter_->registerCallback(&InsMOSNodelet::on_tf_ready, this);
  tf_filter_->registerFailureCallback(
      [this](const CloudConstPtr& cloud, tf2_ros::filter_failure_reasons::FilterFailureReason reason) {
        on_tf_failure(cloud, reason);
      });
  const double check_period = std::clamp(options.tf_timeout / 4, 0.01, 0.25);
  tf_timeout_timer_ =
      nh.createWallTimer(ros::WallDuration(check_period), &InsMOSNodelet::check_tf_timeouts, this);

  // The subscriber feeds on_cloud, which counts the scan and then hands it to the tf filter.
  cloud_sub_.subscribe(nh, "points", waiting_capacity);
  cloud_sub_.registerCallback(&InsMOSNodelet::on_cloud, this);
  NODELET_INFO("listening on %s, waiting for tf %s -> cloud frame (timeout %.2f s)",
               nh.resolveName("points").c_str(), options.odom_frame.c_str(), options.tf_timeout);
}

void InsMOSNodelet::report(diagnostic_updater::DiagnosticStatusWrapper& status) {
  stats_.report(status);
  status.add("model", segmenter_->model_info().path);
  status.add("decision", describe(segmenter_->model_info().decision));
  status.add("refine", settings_.segmenter.refine);
  status.add("deskew", settings_.node.deskew);
  std::lock_guard<std::mutex> lock(live_mutex_);
  status.add("min_box_score Car Pedestrian Cyclist", ros1::min_box_score_text(live_in_use_.min_box_score));
  for (const auto& [key, value] : ros1::refinement_diagnostics(live_in_use_.refinement)) status.add(key, value);
}

// ---------------------------------------------------------------- callback queue
void InsMOSNodelet::on_cloud(const CloudConstPtr& cloud) {
  stats_.received();
  contained("on_cloud", cloud.get(), [&] { accept_cloud(cloud); });
}

void InsMOSNodelet::accept_cloud(const CloudConstPtr& input) {
  // tf at time 0 means "the latest transform": the scan would be aligned with a wrong pose.
  if (input->header.stamp.isZero()) {
    drop(ros1::DropReason::kInvalidStamp, *input, "header.stamp is 0 (tf would give the latest pose, not the scan's)");
    return;
  }
  CloudConstPtr cloud = input;
  if (!input->header.frame_id.empty() && input->header.frame_id.front() == '/') {
    // tf2 rejects "/velodyne" (tf1 style, old bags, some drivers); the outputs carry "velodyne".
    auto renamed = boost::make_shared<sensor_msgs::PointCloud2>(*input);
    renamed->header.frame_id = ros1::strip_leading_slash(input->header.frame_id);
    NODELET_WARN_ONCE("cloud frame_id '%s' has a leading slash, which tf2 does not accept: using '%s'",
                      input->header.frame_id.c_str(), renamed->header.frame_id.c_str());
    cloud = renamed;
  }
  waiting_for_tf_[cloud.get()] = WaitingForTf{Clock::now(), cloud->header.frame_id, cloud->header.stamp};
  try {
    tf_filter_->add(cloud);
  } catch (...) {
    // Counted once: by the filter's failure callback if it got that far, else by contained().
    if (waiting_for_tf_.erase(cloud.get())) throw;
  }
}

void InsMOSNodelet::on_tf_ready(const CloudConstPtr& cloud) {
  contained("on_tf_ready", cloud.get(), [&] { queue_job(cloud); });
}

void InsMOSNodelet::queue_job(const CloudConstPtr& cloud) {
  auto waiting = waiting_for_tf_.find(cloud.get());
  if (waiting == waiting_for_tf_.end()) return;  // timed out before: counted already
  const Clock::time_point arrived = waiting->second.arrived;
  waiting_for_tf_.erase(waiting);

  Job job{cloud, Eigen::Isometry3d::Identity(), arrived, Clock::now()};
  try {
    job.pose = tf2::transformToEigen(
        tf_buffer_->lookupTransform(settings_.node.odom_frame, cloud->header.frame_id, cloud->header.stamp));
  } catch (const tf2::TransformException& e) {
    drop(ros1::DropReason::kTfLookupFailed, *cloud, e.what());
    return;
  }
  std::optional<Job> overrun;
  {
    std::lock_guard<std::mutex> lock(jobs_mutex_);
    if (jobs_.size() >= static_cast<std::size_t>(settings_.node.queue_size)) {
      overrun = jobs_.front();  // the oldest goes unanswered: latency matters more than history,
      jobs_.pop_front();        // but it still joins the window (remember())
      overrun_.push_back(*overrun);
      while (overrun_.size() > overrun_kept_) overrun_.pop_front();
    }
    jobs_.push_back(std::move(job));
  }
  jobs_changed_.notify_one();
  if (overrun) {
    drop(ros1::DropReason::kOverloaded, *overrun->cloud,
         "the core is slower than the input; " + std::to_string(settings_.node.queue_size) +
             " newer scans were waiting (~queue_size); it joins the window unanswered if the window still "
             "reaches it");
  }
}

void InsMOSNodelet::on_tf_failure(const CloudConstPtr& cloud,
                                  tf2_ros::filter_failure_reasons::FilterFailureReason reason) {
  contained("on_tf_failure", nullptr, [&] { count_tf_failure(cloud, reason); });
}

void InsMOSNodelet::count_tf_failure(const CloudConstPtr& cloud,
                                     tf2_ros::filter_failure_reasons::FilterFailureReason reason) {
  if (!waiting_for_tf_.erase(cloud.get())) return;  // timed out before: counted already
  switch (reason) {
    case tf2_ros::filter_failure_reasons::EmptyFrameID:
      drop(ros1::DropReason::kMalformedCloud, *cloud, "empty header.frame_id");
      break;
    case tf2_ros::filter_failure_reasons::OutTheBack:
      drop(ros1::DropReason::kTfTooOld, *cloud, "stamp is older than the tf buffer holds");
      break;
    default:
      drop(ros1::DropReason::kTfUnavailable, *cloud,
           "tf2_ros::MessageFilter gave up (too many scans were waiting for tf, or the transform "
           "failed)");
  }
}

void InsMOSNodelet::check_tf_timeouts(const ros::WallTimerEvent&) {
  contained("check_tf_timeouts", nullptr, [&] { drop_tf_timeouts(); });
}

void InsMOSNodelet::drop_tf_timeouts() {
  const Clock::time_point now = Clock::now();
  const auto timeout = std::chrono::duration<double>(settings_.node.tf_timeout);
  for (auto it = waiting_for_tf_.begin(); it != waiting_for_tf_.end();) {
    if (now - it->second.arrived <= timeout) {
      ++it;
      continue;
    }
    std::string why;
    tf_buffer_->canTransform(settings_.node.odom_frame, it->second.frame, it->second.stamp, &why);
    stats_.dropped(ros1::DropReason::kTfTimeout);
    NODELET_WARN_THROTTLE(1.0, "dropped a scan (frame '%s', stamp %.3f): no tf %s -> %s within "
                          "~tf_timeout = %.2f s: %s", it->second.frame.c_str(), it->second.stamp.toSec(),
                          settings_.node.odom_frame.c_str(), it->second.frame.c_str(),
                          settings_.node.tf_timeout, why.c_str());
    it = waiting_for_tf_.erase(it);
  }
}

void InsMOSNodelet::on_reconfigure(InsMOSConfig& config, std::uint32_t level) {
  contained("dynamic_reconfigure", nullptr, [&] { reconfigure(config, level); });
}

void InsMOSNodelet::reconfigure(const InsMOSConfig& config, std::uint32_t /*level*/) {
  ros1::LiveSettings live;
  try {
    live = ros1::from_reconfigure(config);  // the .cfg ranges already clamp; this keeps one rule
  } catch (const std::invalid_argument& e) {
    NODELET_ERROR("dynamic_reconfigure: %s; keeping the current settings", e.what());
    return;
  }
  std::lock_guard<std::mutex> lock(live_mutex_);
  new_live_ = live;
}

void InsMOSNodelet::drop(ros1::DropReason reason, const sensor_msgs::PointCloud2& cloud, const std::string& why) {
  stats_.dropped(reason);
  NODELET_WARN_THROTTLE(1.0, "dropped a scan (%s; frame '%s', stamp %.3f): %s", ros1::reason_name(reason),
                        cloud.header.frame_id.c_str(), cloud.header.stamp.toSec(), why.c_str());
}

// ---------------------------------------------------------------- processing thread
void InsMOSNodelet::processing_loop() {
  for (;;) {
    // The newest waiting scan is answered (the freshest labels, the least latency); the older
    // ones join the window unanswered, so that it is full (remember()).
    Job job;
    std::deque<Job> older;  // oldest first, all older than `job`
    std::size_t skipped = 0;  // of them, taken from jobs_ here (the rest overflowed queue_size)
    {
      std::unique_lock<std::mutex> lock(jobs_mutex_);
      jobs_changed_.wait(lock, [this] { return stopping_ || !jobs_.empty(); });
      if (stopping_) return;
      older.swap(overrun_);
      for (; jobs_.size() > 1; ++skipped) {
        older.push_back(std::move(jobs_.front()));
        jobs_.pop_front();
      }
      job = std::move(jobs_.front());
      jobs_.pop_front();
    }
    for (std::size_t k = older.size() - skipped; k < older.size(); ++k) {
      drop(ros1::DropReason::kOverloaded, *older[k].cloud,
           "a newer scan was waiting: the newest is answered, this one joins the window unanswered if the "
           "window still reaches it");
    }
    // only the last N - 1 can reach the window of `job`
    const std::size_t first = older.size() > overrun_kept_ ? older.size() - overrun_kept_ : 0;
    for (std::size_t k = first; k < older.size(); ++k)
      contained("remembering an overloaded scan", nullptr, [&] { remember(older[k]); });
    contained("processing", job.cloud.get(), [&] { process(job); });
  }
}

void InsMOSNodelet::process(const Job& job) {
  {
    std::lock_guard<std::mutex> lock(live_mutex_);
    if (new_live_) {
      segmenter_->set_refinement(new_live_->refinement);
      segmenter_->set_min_box_score(new_live_->min_box_score);
      live_in_use_ = *new_live_;
      new_live_.reset();
    }
  }
  const sensor_msgs::PointCloud2& cloud = *job.cloud;
  ros1::ScanLatency latency;
  latency.tf_wait = ms_between(job.arrived, job.tf_ready);
  latency.queue = ms_between(job.tf_ready, Clock::now());
  ros1::ConvertedCloud converted;
  ros1::ScanSummary summary;
  std::string malformed;
  if (!prepare(job, converted, summary, latency, malformed)) {
    drop(ros1::DropReason::kMalformedCloud, cloud, malformed);
    return;
  }

  // An empty cloud is answered with empty outputs; it does not enter the window.
  SegmentationResult result;
  const auto n = static_cast<std::size_t>(converted.points.rows());
  if (n > 0) {
    try {
      result = segmenter_->process(converted.points, job.pose, cloud.header.stamp.toSec());
      if (result.moving.size() != n) {
        throw std::logic_error("answered " + std::to_string(result.moving.size()) + " of " +
                               std::to_string(n) + " points");
      }
    } catch (const std::exception& e) {
      drop(ros1::DropReason::kCoreException, cloud, e.what());
      return;
    }
  }
  report_window_events(result.history_reset, result.intensity_divisor_decided, cloud.header.stamp.toSec());
  latency.core = result.timings;

  const Clock::time_point publish_start = Clock::now();
  publish(job, converted, result);
  const Clock::time_point done = Clock::now();
  latency.publish = ms_between(publish_start, done);
  latency.end_to_end = ms_between(job.arrived, done);

  summary.points = n;
  summary.invalid_points = result.invalid_points;
  summary.moving_points = static_cast<std::size_t>(std::count_if(result.moving.begin(), result.moving.end(), [](std::uint8_t m) { return m != 0; }));
  summary.boxes = result.boxes.size();
  summary.moving_boxes = static_cast<std::size_t>(
      std::count_if(result.boxes.begin(), result.boxes.end(), [](const Box& b) { return b.moving; }));
  summary.window_scans = result.window_scans;
  summary.boxes_below_min_score = result.boxes_below_min_score;
  summary.history_reset = result.history_reset;
  stats_.answered(latency, summary);
}

void InsMOSNodelet::remember(const Job& job) {
  const sensor_msgs::PointCloud2& cloud = *job.cloud;
  ros1::ConvertedCloud converted;
  ros1::ScanSummary summary;
  ros1::ScanLatency latency;
  std::string malformed;
  // Counted as `overloaded` already; a malformed or empty cloud never enters the window.
  if (!prepare(job, converted, summary, latency, malformed) || converted.points.rows() == 0) return;
  try {
    const RememberedScan r = segmenter_->remember(converted.points, job.pose, cloud.header.stamp.toSec());
    report_window_events(r.history_reset, r.intensity_divisor_decided, cloud.header.stamp.toSec());
    stats_.kept_in_window(r.history_reset);
  } catch (const std::exception& e) {
    NODELET_WARN_THROTTLE(1.0, "an overloaded scan (stamp %.3f) could not join the window: %s",
                          cloud.header.stamp.toSec(), e.what());
  }
}

void InsMOSNodelet::report_window_events(bool history_reset, const std::optional<float>& intensity_divisor,
                                         double stamp) {
  if (history_reset) {
    NODELET_INFO("stamp %.3f does not follow the previous scan's: the window and the refinement "
                 "history restarted", stamp);
  }
  if (intensity_divisor && *intensity_divisor != 1.0f) {
    NODELET_WARN("the intensities run up to %g (the model reads [0, 1]): divided by %g from now on; set "
                 "~intensity_scale to silence this", *intensity_divisor, *intensity_divisor);
  }
}

bool InsMOSNodelet::prepare(const Job& job, ros1::ConvertedCloud& converted, ros1::ScanSummary& summary,
                            ros1::ScanLatency& latency, std::string& why) {
  const sensor_msgs::PointCloud2& cloud = *job.cloud;
  const Clock::time_point start = Clock::now();
  try {
    converted = ros1::to_points(cloud, {settings_.node.intensity_field, settings_.node.intensity_scale});
  } catch (const ros1::MalformedCloud& e) {
    why = e.what();
    return false;
  }
  if (!converted.has_intensity && !settings_.node.intensity_field.empty() && converted.points.rows() > 0) {
    NODELET_WARN_ONCE("the clouds have no field '%s' (~intensity_field): intensity 0 is used",
                      settings_.node.intensity_field.c_str());
  }
  const std::size_t clamped = ros1::clamp_intensities(
      converted.points, {settings_.node.intensity_min, settings_.node.intensity_max});
  if (clamped > 0) {
    NODELET_WARN_THROTTLE(10.0, "%zu of %ld intensities (after ~intensity_scale = %g) were outside [%g, %g] "
                          "(~intensity_min, ~intensity_max) and were clamped (the core takes 0-1, 0-255 and 0-65535 "
                          "sensors): check ~intensity_scale", clamped, static_cast<long>(converted.points.rows()),
                          settings_.node.intensity_scale, settings_.node.intensity_min, settings_.node.intensity_max);
  }
  summary.clamped_intensities = clamped;
  const Clock::time_point converted_at = Clock::now();
  latency.convert = ms_between(start, converted_at);
  if (settings_.node.deskew && converted.points.rows() > 0) {
    deskew_points(job, converted.points, summary);
    latency.deskew = ms_between(converted_at, Clock::now());
  }
  return true;
}

void InsMOSNodelet::deskew_points(const Job& job, PointsXYZI& points, ros1::ScanSummary& summary) {
  const sensor_msgs::PointCloud2& cloud = *job.cloud;
  auto skip = [&](ros1::DeskewSkip reason, const std::string& why) {
    summary.deskew_skipped = reason;
    NODELET_WARN_THROTTLE(10.0, "scan not de-skewed (%s; frame '%s', stamp %.3f): %s; it runs as it came (~deskew)",
                          ros1::skip_name(reason), cloud.header.frame_id.c_str(), cloud.header.stamp.toSec(),
                          why.c_str());
  };
  ros1::PointTimes times;
  try {
    times = ros1::read_point_times(cloud);
  } catch (const ros1::TimeFieldError& e) {
    skip(e.reason, e.what());
    return;
  } catch (const ros1::MalformedCloud& e) {
    skip(ros1::DeskewSkip::kBadTimeField, e.what());
    return;
  }
  const DeskewConfig config;
  const std::optional<TimeSpan> span = usable_time_span(times.seconds, config);
  if (!span) {
    skip(ros1::DeskewSkip::kNoValidTimes, "no finite time within " + std::to_string(config.max_time_offset) +
                                              " s of the stamp in field '" + times.field + "'" +
                                              (times.absolute ? " (absolute times)" : ""));
    return;
  }
  // The poses at the sweep's first and last point times, and the stamp's (already known).
  std::vector<double> at = {span->first, 0.0, span->last};
  std::sort(at.begin(), at.end());
  at.erase(std::unique(at.begin(), at.end()), at.end());
  const Clock::time_point deadline =
      job.arrived + std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(settings_.node.tf_timeout));
  std::vector<PoseAtTime> poses;
  for (double t : at) {
    if (t == 0.0) {
      poses.push_back({0.0, job.pose});
      continue;
    }
    std::string why;
    const std::optional<Eigen::Isometry3d> pose =
        wait_for_pose(cloud.header.frame_id, cloud.header.stamp.toSec() + t, deadline, why);
    if (!pose) {
      char when[64];
      std::snprintf(when, sizeof when, "stamp %+.4f s", t);
      skip(ros1::DeskewSkip::kTfUnavailable, "no tf " + settings_.node.odom_frame + " -> " + cloud.header.frame_id +
                                                 " at the sweep's point time (" + when + ") within ~tf_timeout: " + why);
      return;
    }
    poses.push_back({t, *pose});
  }
  DeskewStats stats;
  try {
    stats = deskew(points, times.seconds, SweepMotion(std::move(poses)), config);
  } catch (const std::invalid_argument& e) {  // a tf pose that is not a rigid motion
    skip(ros1::DeskewSkip::kTfUnavailable, e.what());
    return;
  }
  summary.deskewed = true;
  summary.points_without_time = stats.without_time;
  NODELET_INFO_ONCE("de-skewing with the per-point field '%s' (%s convention, %s times): a sweep of %.1f ms",
                    times.field.c_str(), times.sensor, times.absolute ? "absolute" : "relative",
                    (span->last - span->first) * 1e3);
  if (stats.without_time > 0) {
    NODELET_WARN_THROTTLE(10.0, "%zu of %ld points have no usable time in field '%s' (not finite, or beyond %g s of "
                          "the stamp): left as they are", stats.without_time, static_cast<long>(points.rows()),
                          times.field.c_str(), config.max_time_offset);
  }
}

std::optional<Eigen::Isometry3d> InsMOSNodelet::wait_for_pose(const std::string& frame, double time,
                                                              Clock::time_point deadline, std::string& why) {
  ros::Time stamp;
  try {
    stamp = ros::Time(time);  // throws for times before 0 or beyond ros::Time's range
  } catch (const std::exception& e) {
    why = e.what();
    return std::nullopt;
  }
  // Polled on the wall clock: tf2's own timeout runs on ros::Time, which stands still while a
  // bag is paused under use_sim_time.
  for (;;) {
    if (tf_buffer_->canTransform(settings_.node.odom_frame, frame, stamp, &why)) {
      try {
        return tf2::transformToEigen(tf_buffer_->lookupTransform(settings_.node.odom_frame, frame, stamp));
      } catch (const tf2::TransformException& e) {
        why = e.what();
        return std::nullopt;
      }
    }
    if (Clock::now() >= deadline) return std::nullopt;
    {
      std::lock_guard<std::mutex> lock(jobs_mutex_);
      if (stopping_) return std::nullopt;
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(5));
  }
}

void InsMOSNodelet::publish(const Job& job, const ros1::ConvertedCloud& converted, const SegmentationResult& result) {
  const sensor_msgs::PointCloud2& cloud = *job.cloud;
  const std_msgs::Header& header = cloud.header;
  // Only what someone listens to is built.
  if (moving_points_pub_.getNumSubscribers()) {
    moving_points_pub_.publish(ros1::select_points(cloud, result.moving, true));
  }
  if (static_points_pub_.getNumSubscribers()) {
    static_points_pub_.publish(ros1::select_points(cloud, result.moving, false));
  }
  if (labeled_points_pub_.getNumSubscribers()) {
    labeled_points_pub_.publish(ros1::labeled_cloud(header, cloud.width, cloud.height, converted.points, result));
  }
  const std::pair<ros::Publisher*, ros1::BoxSelection> box_topics[] = {
      {&boxes_pub_, ros1::BoxSelection::kAll},
      {&moving_boxes_pub_, ros1::BoxSelection::kMoving},
      {&static_boxes_pub_, ros1::BoxSelection::kStatic}};
  for (const auto& [pub, selection] : box_topics) {
    if (pub->getNumSubscribers()) pub->publish(ros1::boxes_message(header, result.boxes, selection));
  }
  if (markers_pub_.getNumSubscribers()) {
    markers_pub_.publish(
        ros1::box_markers(header, result.boxes, segmenter_->model_info().class_names, settings_.node.marker_view_distance));
  }
}

}  // namespace insmos::ros1

PLUGINLIB_EXPORT_CLASS(insmos::ros1::InsMOSNodelet, nodelet::Nodelet)
