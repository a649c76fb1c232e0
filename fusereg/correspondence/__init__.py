"""Maps between shapes: FUSE and its baselines behind one registry (:mod:`~fusereg.correspondence.maps`),
scan points landing on a template's surface (:mod:`~fusereg.correspondence.template`), and the
quality metrics (:mod:`~fusereg.correspondence.metrics`)."""
