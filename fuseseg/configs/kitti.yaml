# Preset for training on KITTI raw as the paper does (SqueezeSeg's split, shipped with fuseseg), on a GPU.
# Set the data folder: fuseseg train --config kitti --set data.root=/data/kitti_raw
# Everything else is the paper's default (default.yaml): 64 x 512 range image, SGD 0.01 halved every 10k steps,
# batch 32, 48 control points. Point model.rgb_weights at a torchvision mobilenet_v2
# ImageNet state dict to start the RGB branch as the paper does.
data:
  source: kitti-raw
  train_split: train
  val_split: val
  num_workers: 4
train:
  out_dir: runs/kitti_fuseseg
