# A small UniLION for the CPU (tests, CI): every component of the paper model, on a 51.2 m square grid of
# 128 x 128 x 16 voxels, dim 32, three blocks, ResNet-18 on 128x352 images. Output BEV: 96 ch at 64 x 64.
base: paper_lc
name: tiny
dim: 32
grid:
  point_range: [-25.6, -25.6, -3.0, 25.6, 25.6, 5.0]
  voxel_size: [0.4, 0.4, 0.5]                          # -> (Z, Y, X) = (16, 128, 128)
lidar:
  num_filters: [32, 32]
camera:
  backbone: resnet18
  image_size: [128, 352]
  fpn_channels: 64
  depth_channels: 16
  depth_bins: [1.0, 40.0, 1.0]                         # 39 bins
backbone3d:
  num_blocks: 3                                        # Z: 16 -> 8 -> 4 -> 2
  windows: [[8, 8, 16], [8, 8, 8], [8, 8, 4]]
  group_sizes: [256, 128, 64]
  output_window: [8, 8, 2]
  output_group_size: 64
  drop_path: 0.1
temporal:
  enabled: true
bev:
  num_filters: [32, 32, 64]
  num_upsample_filters: [32, 32, 32]
