"""ROS adapters shared by the nodes and the CLI (these modules import rclpy)."""
