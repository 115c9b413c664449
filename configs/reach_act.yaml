# The embedded default of lerobot-conformal-dagger, written out: conformal_reach, a small ACT
# trained on 50 "left" demos, 6 rounds of 10 episodes, the expert switching to "right" at
# episode 20 (round 2). Run: lerobot-conformal-dagger --config_path=configs/reach_act.yaml
world: conformal_reach
images: false
shift:
  kind: sudden
  before: left
  after: right
  at_episode: 20
policy:
  type: act
  demos: 50
  calibration_demos: 10
  train_steps: 800
  chunk_size: 10
  n_action_steps: 1
  dim_model: 64
conformal:
  alpha: 0.1
  lr: 0.15
  score_groups:
    - {name: position, dims: [0, 1, 2], kind: norm}
    - {name: yaw, dims: [3], kind: signed}
  uncertainty: {groups: [position], horizon_steps: 5, reduce: mean}
gate:
  type: conformal
  p_h: 0.1
  handover_steps: 1
  tau_scale: 2.0  # tau = 2 x the warm-started u_t
rounds: 6
episodes_per_round: 10
finetune_steps: 200
output_dir: outputs/dagger_reach_act
