# rl-zoo style hyperparameters for CSRL (every key but n_timesteps/policy goes to CSRL(...)).
CSRL/PickupPlace-v0:
  n_timesteps: 50000
  policy: 'TabularPolicy'
  m: 1
  gamma: 0.99
