"""The scan's line stream, cleaned: per-line outlier and table removal (:mod:`.cleaning`) and the
assembly of lines into a scan with an account of every line received, malformed, dropped or
missing, and the passes told by the lines' stamps (:mod:`.scan_assembly`)."""
