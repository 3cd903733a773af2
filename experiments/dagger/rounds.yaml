# DAgger's rounds at CPU size (docs/dagger.md), shared by every policy's DAgger experiment: 3 rounds
# of 2 rollouts per scenario (10 episodes) at beta 0.5, 0.25, 0.125, each followed by 100 optimiser
# steps on the aggregate; the artifact is the round that scores best on 2 closed-loop validation
# episodes per scenario (success - 0.5 x collision, no final approach); 2 rounds without a gain stop.
dagger:
  iterations: 3
  episodes: 2
  beta: 0.5
  beta_decay: 0.5
  val_episodes: 2
  collision_weight: 0.5
  max_steps: 100
  batch_size: 64
  lr: 1.0e-4
  patience: 2
  workers: 2
