"""Data in and out: rosbag2 MCAP reading and writing (:mod:`.bagio`), PointCloud2 conversion
(:mod:`.pointcloud`), point files (:mod:`.pointfiles`), message conversion (:mod:`.messages`),
scans read from and written to bags (:mod:`.scan_bags`) and the report's picture
(:mod:`.plotting`)."""
