# Quality: longer training with a wider network (about 3x the default training time).
train:
  steps: 6000
  batch_size: 4096
arch:
  width: 192
ode:
  method: rk4
  forward_steps: 8
  inverse_steps: 8
