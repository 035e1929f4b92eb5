# Default private parameters of the insmos nodelet / insmos_node (docs/ROS.md has them all).
# launch/insmos.launch loads this file; pass params:=your.yaml to use another.

# model: ""                 # NAME.json (NAME.safetensors beside it); unset: the package's models/default.json
# n_scans: 10               # window length; unset: the model's
odom_frame: odom            # fixed frame; the node waits for tf odom_frame -> cloud frame at each stamp
intensity_field: intensity  # cloud field used as intensity (reflectivity, remission, ...); "" = none (0)
intensity_scale: 1.0        # intensity = field value * scale (the model expects KITTI's 0..1 remission)
num_threads: 2              # threads of the core; results do not depend on it
refine: true                # instance-based refinement (paper Alg. 1)
deskew: false               # move each point to the stamp with its time field (time/t/timestamp) and tf (docs/ROS.md §1)
tf_timeout: 0.5             # s (wall clock) a scan may wait for its tf before it is dropped
queue_size: 5               # scans waiting for the core; the newest is answered, the older join the window unanswered (for tf: max(queue_size, 10))
diagnostic_period: 1.0      # s between /diagnostics
# marker_view_distance: 60.0  # m, rviz camera to sensor the marker text is sized for (config/insmos.rviz's)

# Boxes published per class from this score on; unset: the model's detector.min_box_score (chosen
# on validation data by train.py calibrate); 0 publishes every box the detector keeps.
# min_box_score_car: 0.0
# min_box_score_pedestrian: 0.0
# min_box_score_cyclist: 0.0

# Refinement thresholds: unset, the model's own values are used (DESIGN §5's defaults below; the
# one table of them, with ranges, is include/insmos/refinement_parameters.def, and a test holds
# this list to it). They can also be changed at run time with dynamic_reconfigure.
# alpha0: 0.6
# alpha1: 0.3
# beta0: 1.0e-5
# beta1: 5
# theta0: 5
# theta1: 3
# z_lift: 0.03
# match_xy: 1.0
# match_z: 0.5
# match_size: 0.3
# alpha_static: 0.0        # 0: off (the paper); the shipped model's calibration sets its own
