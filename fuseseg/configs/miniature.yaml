# Preset of the experiments in miniature (experiments/run_miniature.py): the paper's Table 1 / Table 3 / RGB-only
# comparison on synthetic scenes, sized for 2 shared CPU cores (a run of 250 steps takes 3-15 minutes).
# Only the keys that differ from default.yaml are listed. Compared with the paper's setting:
# - a 64 x 128 range image over the same 90 degrees (1/4 of the columns) and the camera image at 1/2 scale
#   (at 1/4 scale MobileNetV2's stride-8 cells are wider than a person 20-30 m away, and whether FuseSeg learns to
#   use the image at all depended on the seed: see experiments/diagnosis_image_scale.md);
# - no CRF (it costs a third of SqueezeSeg's step on the CPU and is the same for every variant);
# - AdamW at 2e-3 halved every 100 steps for 250 steps of 4 frames: SGD at the paper's 0.01 needs far more
#   steps (a pilot: SqueezeSeg reached 26 mean IoU after 600 SGD steps, 32 after 400 AdamW steps);
# - the MobileNetV2 branch starts from random weights (no ImageNet file on this machine; the paper starts from
#   ImageNet), so FuseSeg must learn its colour features from 48 scenes;
# - scenes with more people than the generator's default (pedestrians 2-6, cyclists 2-5, mannequins 2-6), so that
#   48 scenes hold enough of the classes that colour tells apart.
data:
  source: synthetic
  synthetic_train_samples: 48
  synthetic_val_samples: 16
  synthetic_options: {azimuth_steps: 1044, pedestrians: [2, 6], cyclists: [2, 5], mannequins: [2, 6]}
  range_width: 128
  image_scale: 0.5
model:
  crf: false
optim:
  name: adamw
  lr: 0.002
  lr_step: 100
train:
  out_dir: experiments/work/runs/miniature
  steps: 250
  batch_size: 4
  log_every: 10
  checkpoint_every: 50
  eval_every_epochs: 4
eval:
  batch_size: 4
