"""Raw scans: cleanup into one metric, oriented body (:mod:`~fusereg.scan.cleanup`) and a virtual
scanner that makes scans with known truth (:mod:`~fusereg.scan.scanner`)."""
