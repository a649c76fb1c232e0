"""Named landmarks: the JSON format and snapping (:mod:`~fusereg.landmarks.format`), automatic
detection over labelling hypotheses (:mod:`~fusereg.landmarks.detection`), picking by hand
(:mod:`~fusereg.landmarks.picking`)."""
