# The embedded default of lerobot-conformal-dagger, written out: conformal_reach, a small ACT
# trained on 200 "left" demos (recorded with DART noise 0.3), 6 rounds of 20 episodes, the
# expert switching to "right" at episode 40 (round 2), recency-weighted fine-tuning and a
# re-warm-start of the trackers after each one.
# Run: lerobot-conformal-dagger --config_path=configs/reach_act.yaml
world: conformal_reach
images: false
shift:
  kind: sudden
  before: left
  after: right
  at_episode: 40
policy:
  type: act
  demos: 200
  demo_noise: 0.3
  calibration_demos: 10
  train_steps: 2000
  chunk_size: 10
  n_action_steps: 1
  dim_model: 64
conformal:
  alpha: 0.1
  lr: 0.05
  score_groups:
    - {name: position, dims: [0, 1, 2], kind: norm}
    - {name: dim3, dims: [3], kind: signed}  # yaw here; the embedded default names it for both worlds
  uncertainty: {groups: [position], horizon_steps: 5, reduce: mean}
gate:
  type: conformal
  p_h: 0.2
  handover_steps: 1
  tau_scale: 3.0  # tau = 3 x the warm-started u_t
rounds: 6
episodes_per_round: 20
finetune_steps: 400
finetune_recency: 0.3
recalibration_every: 5
eval_episodes: 10
output_dir: outputs/dagger_reach_act
