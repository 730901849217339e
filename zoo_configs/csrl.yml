# rl-zoo style hyperparameters for CSRL (every key but n_timesteps/policy goes to CSRL(...)).
CSRL/PickupPlace-v0:
  n_timesteps: 50000
  policy: 'TabularPolicy'
  m: 1
  gamma: 0.99

CSRL/PickupPlace2-v0:
  n_timesteps: 60000
  policy: 'TabularPolicy'
  m: 1
  gamma: 0.999

CSRL/Household-v0:
  n_timesteps: 60000
  policy: 'TabularPolicy'
  m: 1
  gamma: 0.99
