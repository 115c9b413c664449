# gym_hil PandaPickCube (lerobot's Franka Panda in MuJoCo), state only, a small ACT trained
# on 30 "top" grasps; the expert switches to the slanted "side" approach at episode 10.
# Run: lerobot-conformal-dagger --config_path=configs/pick_act.yaml
world: panda_pick
shift: {kind: sudden, before: top, after: side, at_episode: 10}
policy:
  type: act
  demos: 30
  calibration_demos: 5
  train_steps: 800
  chunk_size: 10
  n_action_steps: 1
conformal:
  alpha: 0.1
  lr: 0.05
gate: {type: conformal, p_h: 0.2, handover_steps: 1, tau_scale: 2.0}
rounds: 4
episodes_per_round: 5
finetune_steps: 200
output_dir: outputs/dagger_pick_act
