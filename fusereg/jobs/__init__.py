"""What the commands do, end to end, over the library and the pipeline: ``fusereg match``
(:mod:`~fusereg.jobs.match`), ``fusereg register`` (:mod:`~fusereg.jobs.register`), ``fusereg demo``
(:mod:`~fusereg.jobs.demo`) and ``fusereg demo --match`` (:mod:`~fusereg.jobs.match_demo`)."""
