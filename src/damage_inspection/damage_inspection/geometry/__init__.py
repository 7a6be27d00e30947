"""The part's nominal geometry, estimated from the scan itself: the part frame (:mod:`.frames`),
the cylinder and table fits (:mod:`.fitting`), per-pass registration to the cylinder
(:mod:`.registration`) and the end faces (:mod:`.end_faces`)."""
