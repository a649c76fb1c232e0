# The paper's embedding: geodesic distances only, without fusereg's front/back orientation channel.
embedding:
  orientation_weight: 0.0
