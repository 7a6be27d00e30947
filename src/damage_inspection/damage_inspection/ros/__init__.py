"""ROS adapters shared by the nodes and the CLI: parameters, QoS, topics, stage messages, the
node launcher, the DDS environment of the suite's own processes and the markers' geometry."""
