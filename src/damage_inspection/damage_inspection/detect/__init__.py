"""Finding damage on the fitted cylinder: the deviation map of 0.05 mm slices (:mod:`.slicing`),
wavelet features (:mod:`.wavelets`), the classical threshold detector
(:mod:`.threshold_detector`), the LSTM slice classifier (:mod:`.classifier`), damage ranges from
labelled slices (:mod:`.ranges`) and the evidence test every range must pass
(:mod:`.significance`)."""
