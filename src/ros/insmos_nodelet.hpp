// The insmos/InsMOSNodelet plugin: PointCloud2 + tf in, moving/static/labelled clouds, boxes,
// markers and diagnostics out (DESIGN §8, docs/ROS.md).
//
// Threads: every ROS callback (cloud arrival, tf ready/failure, timers, dynamic_reconfigure)
// runs on the nodelet's single-threaded callback queue and only does bookkeeping; the core runs
// on one processing thread of its own, so a slow scan never holds up the callbacks (which would
// let roscpp drop clouds without anyone counting them) nor makes waiting scans look like tf
// timeouts.
#pragma once

#include <chrono>
#include <condition_variable>
#include <deque>
#include <memory>
#include <mutex>
#include <optional>
#include <thread>
#include <unordered_map>

#include <Eigen/Geometry>
#include <boost/thread/recursive_mutex.hpp>
#include <diagnostic_updater/diagnostic_updater.h>
#include <dynamic_reconfigure/server.h>
#include <message_filters/subscriber.h>
#include <nodelet/nodelet.h>
#include <ros/ros.h>
#include <sensor_msgs/PointCloud2.h>
#include <tf2_ros/buffer.h>
#include <tf2_ros/message_filter.h>
#include <tf2_ros/transform_listener.h>

#include <insmos/InsMOSConfig.h>

#include "cloud_conversion.hpp"
#include "insmos/deskew.hpp"
#include "insmos/segmenter.hpp"
#include "params.hpp"
#include "point_times.hpp"
#include "refinement_params.hpp"
#include "scan_stats.hpp"

namespace insmos::ros1 {

class InsMOSNodelet : public nodelet::Nodelet {
 public:
  InsMOSNodelet();
  ~InsMOSNodelet() override;

 private:
  using Clock = std::chrono::steady_clock;
  using CloudConstPtr = sensor_msgs::PointCloud2ConstPtr;

  // A scan whose pose is known, waiting for the processing thread.
  struct Job {
    CloudConstPtr cloud;
    Eigen::Isometry3d pose;  // of the sensor (cloud frame) in odom_frame
    Clock::time_point arrived, tf_ready;
  };
  // A scan inside the tf2_ros::MessageFilter.
  struct WaitingForTf {
    Clock::time_point arrived;
    std::string frame;
    ros::Time stamp;
  };

  void onInit() override;
  void start();
  void shut_down();
  void load_model();
  void start_reconfigure();
  void start_ros_io();

  // Runs `body` (a callback's work) so that no exception leaves it: an unexpected one is logged
  // and, where a scan is given, counted as its drop (internal_error).
  template <typename Body>
  void contained(const char* where, const sensor_msgs::PointCloud2* scan, Body&& body);

  void on_cloud(const CloudConstPtr& cloud);
  void accept_cloud(const CloudConstPtr& cloud);
  void on_tf_ready(const CloudConstPtr& cloud);
  void queue_job(const CloudConstPtr& cloud);
  void on_tf_failure(const CloudConstPtr& cloud, tf2_ros::filter_failure_reasons::FilterFailureReason reason);
  void count_tf_failure(const CloudConstPtr& cloud, tf2_ros::filter_failure_reasons::FilterFailureReason reason);
  void check_tf_timeouts(const ros::WallTimerEvent&);
  void drop_tf_timeouts();
  void on_reconfigure(InsMOSConfig& config, std::uint32_t level);
  void reconfigure(const InsMOSConfig& config, std::uint32_t level);
  void report(diagnostic_updater::DiagnosticStatusWrapper& status);
  void drop(ros1::DropReason reason, const sensor_msgs::PointCloud2& cloud, const std::string& why);

  void processing_loop();
  void process(const Job& job);
  // An `overloaded` scan (counted dropped already) joins the window unanswered
  // (Segmenter::remember), so that the next scans answered see the full window the model was
  // trained on instead of one with holes (docs/ROS.md, "When the core cannot keep up").
  void remember(const Job& job);
  // A job's points as the core takes them: converted (false with the reason in `why` when the
  // cloud is malformed), intensities clamped, de-skewed when ~deskew is on.
  bool prepare(const Job& job, ros1::ConvertedCloud& converted, ros1::ScanSummary& summary,
               ros1::ScanLatency& latency, std::string& why);
  // Says once what the window's reset and the intensity range decision mean.
  void report_window_events(bool history_reset, const std::optional<float>& intensity_divisor, double stamp);
  // ~deskew: every point moved to the sensor frame at the stamp (insmos/deskew.hpp). When the
  // times or the tf of the sweep's ends are missing, the points stay as they are and `summary`
  // says why (warned, throttled, and counted in the diagnostics).
  void deskew_points(const Job& job, PointsXYZI& points, ros1::ScanSummary& summary);
  // The pose of `frame` in odom_frame at `time` (s), waiting for tf until `deadline` (wall);
  // nullopt with tf's reason in `why`.
  std::optional<Eigen::Isometry3d> wait_for_pose(const std::string& frame, double time, Clock::time_point deadline,
                                                 std::string& why);
  void publish(const Job& job, const ros1::ConvertedCloud& converted, const SegmentationResult& result);

  ros1::Settings settings_;
  std::unique_ptr<Segmenter> segmenter_;
  ros1::ScanStats stats_;

  // tf: the buffer outlives the filter, which registered callbacks in it.
  std::unique_ptr<tf2_ros::Buffer> tf_buffer_;
  std::unique_ptr<tf2_ros::TransformListener> tf_listener_;
  message_filters::Subscriber<sensor_msgs::PointCloud2> cloud_sub_;
  std::unique_ptr<tf2_ros::MessageFilter<sensor_msgs::PointCloud2>> tf_filter_;
  // Only touched on the callback queue. A scan that timed out is no longer here, so when the
  // filter releases it later it is ignored: it has been counted as dropped already.
  std::unordered_map<const sensor_msgs::PointCloud2*, WaitingForTf> waiting_for_tf_;
  ros::WallTimer tf_timeout_timer_;

  ros::Publisher moving_points_pub_, static_points_pub_, labeled_points_pub_;
  ros::Publisher boxes_pub_, moving_boxes_pub_, static_boxes_pub_, markers_pub_;

  std::unique_ptr<diagnostic_updater::Updater> diagnostics_;
  ros::WallTimer diagnostics_timer_;

  boost::recursive_mutex reconfigure_mutex_;
  std::unique_ptr<dynamic_reconfigure::Server<InsMOSConfig>> reconfigure_;
  std::mutex live_mutex_;
  std::optional<ros1::LiveSettings> new_live_;  // from dynamic_reconfigure, applied by the processing thread
  ros1::LiveSettings live_in_use_;              // for the diagnostics

  std::mutex jobs_mutex_;
  std::condition_variable jobs_changed_;
  std::deque<Job> jobs_;
  // `overloaded` scans waiting to join the window (remember()), oldest first; only the last
  // n_scans - 1 can reach the window of the next scan answered, so no more are kept.
  std::deque<Job> overrun_;
  std::size_t overrun_kept_ = 0;
  bool stopping_ = false;
  std::thread processing_thread_;  // last: started after everything it uses exists
};

}  // namespace insmos::ros1
