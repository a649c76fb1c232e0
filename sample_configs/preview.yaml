# Fast preview: about a quarter of the default training, coarser integration.
# Use: fusereg match A B --landmarks L --out DIR --config sample_configs/preview.yaml
train:
  steps: 800
  batch_size: 1024
ode:
  method: midpoint
  forward_steps: 4
  inverse_steps: 4
