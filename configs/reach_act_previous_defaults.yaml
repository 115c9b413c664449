# The defaults of lerobot-conformal-dagger before the "pays off" changes, for the before/after
# table in docs/dagger.md: 50 plain demos, 800 training steps, IQT lr 0.15, p_h 0.1,
# tau = 2 x the warm start, 6 rounds of 10 episodes, uniform fine-tuning of 200 steps, the
# IQT state carried over unchanged. (Runs on the current code: environment_state is
# normalised and the policy replans before acting, which the old code did not.)
# Run: lerobot-conformal-dagger --config_path=configs/reach_act_previous_defaults.yaml
world: conformal_reach
shift: {kind: sudden, before: left, after: right, at_episode: 20}
policy:
  type: act
  demos: 50
  demo_noise: 0.0
  calibration_demos: 10
  train_steps: 800
  chunk_size: 10
  n_action_steps: 1
  dim_model: 64
conformal:
  alpha: 0.1
  lr: 0.15
gate: {type: conformal, p_h: 0.1, handover_steps: 1, tau_scale: 2.0}
rounds: 6
episodes_per_round: 10
finetune_steps: 200
finetune_recency: 1.0
recalibration_every: 0
eval_episodes: 10
output_dir: outputs/dagger_reach_act_previous_defaults
