# Quality: longer training with a wider network (about 3x the default training time).
# Use with fusereg run / batch / match / bench match: --config sample_configs/quality.yaml
train:
  steps: 6000
  batch_size: 4096
arch:
  width: 192
ode:
  method: rk4
  forward_steps: 8
  inverse_steps: 8
