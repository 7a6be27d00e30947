"""damage_inspection: inline metrology of surface damage on laser-scanned cylinders.

The library is layered; a module imports only from its own layer or the layers listed before it
(``tests/test_layering.py`` fails on an upward import):

``core``      the report's records (part estimate, damage ranges) and the metrics comparing them;
``clean``     the scan's line stream: per-line cleaning, scan assembly with its account of lines;
``geometry``  the part frame, cylinder and plane fits, per-pass registration, end faces;
``detect``    deviation map, wavelet features, threshold detector, LSTM classifier, ranges and
              their evidence test;
``sim``       damage shapes and the scanner simulator that makes training data and test bags;
``pipeline``  the stages end to end (cleaned points in, damage report out);
``io``        rosbag2 MCAP, point files, PointCloud2, messages, scan bags, report pictures;
``learn``     training the classifier and evaluating the detector;
``ros``       ROS adapters shared by the nodes and the CLI (parameters, QoS, topics, launcher);
``nodes``     the node suite, thin adapters over ``pipeline``;
``cli``       the ``damage-inspect`` command.

Everything below ``io`` is ROS-free: numpy in, numpy out.
"""

__version__ = "0.1.0"
