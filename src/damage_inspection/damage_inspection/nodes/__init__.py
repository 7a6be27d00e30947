"""The node suite: one rclpy node a stage, each a thin adapter over
:mod:`damage_inspection.pipeline`."""
