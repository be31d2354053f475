# Preset of `fuseseg demo` (also `fuseseg train --config demo`): the system end to end in minutes on 2 CPU cores.
# Only the keys that differ from default.yaml are listed. It is the miniature preset (see miniature.yaml for
# why each setting differs from the paper's) with fewer scenes and steps, so that data generation, two
# trainings, the evaluation and the pictures fit in under 10 minutes; the demo also caps each training run's
# time (train.max_time_s) from what is left of its budget.
data:
  source: synthetic
  synthetic_train_samples: 40
  synthetic_val_samples: 12
  synthetic_options: {azimuth_steps: 1044, pedestrians: [2, 6], cyclists: [2, 5], mannequins: [2, 6]}
  range_width: 128
  image_scale: 0.5
model:
  crf: false
optim:
  name: adamw
  lr: 0.002
  lr_step: 60
train:
  out_dir: demo_out/runs/fuseseg
  steps: 160
  batch_size: 4
  log_every: 5
  checkpoint_every: 50
  eval_every_epochs: 0
eval:
  batch_size: 4
