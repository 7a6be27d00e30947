# Parameters of the seven nodes (ROS 2 parameter file). SI units: metres, seconds, radians.
# Each is declared by its node with a description and a range: a value out of range stops the
# node at start-up with a message naming it. `damage-inspect run` overrides bag_path and rate.
# Keys match a node of that name in any namespace (/**/name): `--namespace arm1` keeps them.
/**/scan_replayer:
  ros__parameters:
    bag_path: ""
    rate: 1.0                  # 1: recorded timing; 0: as fast as subscribers take the lines
    loop: false
    wait_for_subscribers: 1    # start once the cleaner is listening
    wait_timeout_s: 30.0
    start_delay_s: 0.5
    scan_id: ""                # for synthesised markers; default: the bag's name
    frame_id: aacmm_base
    publish_clock: false       # /clock from the bag's log times, for nodes with use_sim_time

/**/cleaner:
  ros__parameters:
    clean_lines: true          # spikes and fragments along each laser line
    completion_grace_s: 2.0    # after COMPLETED, wait this long since the last line for more
    quiet_timeout_s: 10.0      # close an open scan when the stream goes quiet
    history_window_s: 1.0
    max_line_points: 1000000   # a line message with more points is refused unread, counted
    max_scan_points: 50000000  # a scan holds at most this many: lines beyond refused, counted
    reorder_window_s: 0.2      # lines and markers taken in stamp order after this long
    scan_lines_reliability: reliable   # best_effort: also a sensor-data driver
    find_table: true           # find and clip the table plane (never given by hand)
    table_threshold: 0.0002
    table_band: 0.0003
    remove_outliers: true
    remove_duplicates: true
    duplicate_tolerance: 0.000002
    decimate_voxel: 0.0        # 0: keep every point
    seed: 0

/**/feature_fitter:
  ros__parameters:
    seed: 0

/**/slicer_cwt:
  ros__parameters:
    slice_pitch: 0.00005       # 0.05 mm (thesis 6.2.6)
    angle_bins: 0              # 0: from the arc length, at least 360
    register_passes: true      # each pass moved onto the fitted cylinder before slicing
    pending_scans: 4           # scans kept while waiting for their cloud or nominal

/**/lstm_classifier:
  ros__parameters:
    detector: auto             # auto | lstm | threshold
    model_path: ""             # empty: the model shipped in the package
    probability_threshold: 0.5
    k_sigma: 4.0

/**/damage_publisher:
  ros__parameters:
    slice_pitch: 0.00005
    probability_threshold: 0.5
    evidence_gate: true        # a range only where the points show it above the scan's noise
    evidence_alpha: 0.01       # false-discovery rate of that test over a scan's ranges
    pending_scans: 4
    part_frame_id: ""          # child frame on /tf_static; empty: inspected_part (NS/inspected_part)
    tolerance_file: ""         # YAML of limits per kind and zone: each report gets a verdict
    tolerance_mm: 0.0          # one depth limit (mm) when no tolerance_file; 0: no verdict

/**/inspector:
  ros__parameters:
    timeout_s: 300.0           # an inspection goal without a timeout gives up after this long
    frame_id: aacmm_base       # frame of the markers it sends (start, abort, bags without markers)
