# Preset of `fuseseg demo` (and `fuseseg train --config demo`): the system end to end in minutes on 2 CPU cores.
# Only the keys that differ from default.yaml are listed. Compared with the paper's setting (default.yaml):
# a 64 x 128 range image over the same 90 degrees (1/4 of the columns), the camera image at 1/4 scale, no CRF,
# a short schedule with AdamW, and scenes with more people than the generator's default, so that a few dozen
# scenes hold enough pedestrians, cyclists and mannequins to learn from.
data:
  source: synthetic
  synthetic_train_samples: 48
  synthetic_val_samples: 12
  synthetic_options: {azimuth_steps: 1044, pedestrians: [2, 6], cyclists: [2, 5], mannequins: [2, 6]}
  range_width: 128
  image_scale: 0.25
model:
  crf: false
optim:
  name: adamw
  lr: 0.002
  lr_step: 150
  weight_decay: 0.0001
train:
  out_dir: demo_out/runs/fuseseg
  steps: 300
  batch_size: 4
  log_every: 5
  checkpoint_every: 50
  eval_every_epochs: 0
eval:
  batch_size: 4
