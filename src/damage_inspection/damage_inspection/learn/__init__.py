"""Training the slice classifier on simulated scans (:mod:`.training`) and evaluating the whole
detector on held-out simulated scans (:mod:`.evaluation`)."""
