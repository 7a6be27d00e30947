# The node table of the suite: one entry per process. Read by the rclpy-only launcher
# (damage_inspection.ros.launcher, `damage-inspect launch`) and by damage_inspection.launch.py
# (launch_ros, for stock ROS 2 installs). Parameters come from params.yaml beside this file.
nodes:
  - name: scan_replayer
    package: damage_inspection
    executable: scan_replayer
    respawn: true
  - name: cleaner
    package: damage_inspection
    executable: cleaner
    respawn: true
  - name: feature_fitter
    package: damage_inspection
    executable: feature_fitter
    respawn: true
  - name: slicer_cwt
    package: damage_inspection
    executable: slicer_cwt
    respawn: true
  - name: lstm_classifier
    package: damage_inspection
    executable: lstm_classifier
    respawn: true
  - name: damage_publisher
    package: damage_inspection
    executable: damage_publisher
    respawn: true
  - name: inspector
    package: damage_inspection
    executable: inspector
    respawn: true
