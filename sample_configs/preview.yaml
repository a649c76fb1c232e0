# Fast preview: about a quarter of the default training, coarser integration.
# Each top-level key sets that parameter on every node of a graph that has it (here: both flows
# of match_meshes, and its map); `nodes: {NODE: {PARAM: ...}}` would set one node only.
# Use: fusereg run match_meshes --config sample_configs/preview.yaml --input ... --out DIR
#      fusereg match A B --landmarks L --out DIR --config sample_configs/preview.yaml
train:
  steps: 800
  batch_size: 1024
ode:
  method: midpoint
  forward_steps: 4
  inverse_steps: 4
