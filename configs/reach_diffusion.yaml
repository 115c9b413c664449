# conformal_reach with a small Diffusion Policy base (n_obs_steps 2, horizon 16, 8 action
# steps per chunk). Run: lerobot-conformal-dagger --config_path=configs/reach_diffusion.yaml
world: conformal_reach
shift: {kind: sudden, before: left, after: right, at_episode: 20}
policy:
  type: diffusion
  demos: 50
  calibration_demos: 10
  train_steps: 800
  horizon: 16
  n_action_steps: 8
conformal:
  alpha: 0.1
  lr: 0.05
gate: {type: conformal, p_h: 0.2, handover_steps: 1, tau_scale: 2.0}
rounds: 6
episodes_per_round: 10
finetune_steps: 200
output_dir: outputs/dagger_reach_diffusion
