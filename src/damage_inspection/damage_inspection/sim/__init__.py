"""Synthetic parts and scans: damage shapes as radial deviation fields (:mod:`.damage_shapes`) and
the laser-line scanner simulator with its ground truth (:mod:`.simulator`)."""
