"""lstm_classifier: the damage probability of every slice.

Runs the slice-sequence LSTM shipped in the package over the slices' features (or, with
``detector: threshold``, or while no model is shipped, the classical deviation-threshold
detector, named as such in the labels and the report).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from rclpy.node import Node

from damage_inspection.io.messages import header
from damage_inspection.pipeline import SliceStage, classify_stage, preload_classifier
from damage_inspection.ros.diagnostics import report_scan
from damage_inspection.ros.node_main import HistoryFilter, run_node, stage_failure
from damage_inspection.ros.params import declare_detect_params
from damage_inspection.ros.qos import STAGE, TOPIC_LABELS, TOPIC_SLICES, relative
from damage_inspection.ros.stage_msgs import (
    dmap_from_msg,
    msg_array,
    timing_fields,
    timing_from,
)


class LstmClassifier(Node):
    """SliceProfiles -> SliceLabels."""

    def __init__(self) -> None:
        super().__init__("lstm_classifier")
        from damage_inspection_msgs.msg import SliceLabels, SliceProfiles

        self.params = declare_detect_params(self)
        self._history = HistoryFilter(self)
        # Subscribe first: what arrives while torch and the weights load waits in the reader.
        self._publisher = self.create_publisher(SliceLabels, relative(TOPIC_LABELS), STAGE)
        self.create_subscription(SliceProfiles, relative(TOPIC_SLICES), self._on_slices, STAGE)
        problem = preload_classifier(self.params, prefer_torch=True)
        if problem is None:
            self.get_logger().info(f"detector {self.params.detector}: ready")
        elif self.params.detector == "lstm":
            raise ValueError(f"detector 'lstm': {problem}")
        else:
            self.get_logger().warning(f"{problem}: using the threshold detector")

    def _on_slices(self, msg: Any) -> None:
        from damage_inspection_msgs.msg import SliceLabels

        if self._history.is_history(msg, self._on_slices):
            return
        t0 = time.perf_counter()
        warnings: list[str] = [self._history.recovering] if self._history.recovering else []
        detector = ""
        probability = np.zeros(0, np.float32)
        if msg.part_found and msg.slice_count:
            try:
                dmap, features = dmap_from_msg(msg, msg.part.radius)
                labels = classify_stage(SliceStage(dmap, features), self.params)
                probability, detector = labels.probability, labels.detector
                warnings += labels.warnings
            except Exception as exc:  # noqa: BLE001 - one bad scan must not stop the node
                warnings.append(stage_failure(self, "slice classification", exc))
        out = SliceLabels(
            header=header(msg.header.frame_id, self.get_clock().now().nanoseconds),
            scan_id=msg.scan_id,
            detector=detector,
            damage_probability=msg_array(probability, np.float32),
            warnings=warnings,
            **timing_fields(timing_from(msg) | {"classify": time.perf_counter() - t0}),
        )
        self._publisher.publish(out)
        report_scan(self, msg.scan_id, time.perf_counter() - t0, len(warnings))
        damaged = int(np.count_nonzero(probability >= self.params.probability_threshold))
        self.get_logger().info(f"scan {msg.scan_id!r}: {damaged} of {probability.size} slices "
                               f"damaged ({detector or 'no slices'})")


def main(args: list[str] | None = None) -> None:
    """Console entry point ``lstm_classifier``."""
    run_node(LstmClassifier, args)


if __name__ == "__main__":
    main()
