# The paper's embedding: geodesic distances only, without fusereg's front/back orientation channel.
# Use with fusereg run / batch / match / bench match: --config sample_configs/pure_gfe.yaml
embedding:
  orientation_weight: 0.0
