# UniLION, LiDAR + camera (LC), light image backbone: ResNet-50 at 256x704 (paper section 4.1, Table
# "different linear RNN operators"). One set of weights also serves L at call time (no camera voxels).
# Every key is listed; see unilion/model/config.py for what each means.
name: paper_lc
dim: 128
grid:
  point_range: [-54.0, -54.0, -3.0, 54.0, 54.0, 5.0]   # x0, y0, z0, x1, y1, z1 (m)
  voxel_size: [0.3, 0.3, 0.25]                         # -> (Z, Y, X) = (32, 360, 360)
lidar:
  in_channels: 5             # x, y, z, intensity, dt of the sweep
  num_filters: [128, 128]    # two PFN layers (11 -> 64 | concat max -> 128 -> 128)
  norm: batch                # BatchNorm1d(eps 1e-3, momentum 0.01) | layer
camera:
  enabled: true
  backbone: resnet50         # resnet18 | resnet34 | resnet50 | swin_t (torchvision, weights=None)
  weights: null              # local file with torchvision parameter names; null = random init
  image_size: [256, 704]     # H, W
  num_cameras: 6
  fpn_channels: 256
  depth_channels: 64         # LiDAR sparse-depth branch
  depth_bins: [1.0, 60.0, 0.5]   # arange(start, stop, step): 118 bins
  top_k: 4
  depth_loss_weight: 0.05
  feature_stride: 8
backbone3d:
  operator: mamba
  num_blocks: 4
  windows: [[13, 13, 32], [13, 13, 16], [13, 13, 8], [13, 13, 4]]   # (x, y, z) per block
  group_sizes: [4096, 2048, 1024, 512]
  block_down_scale: [2, 2, 2]    # voxel merging inside a block, (x, y, z)
  z_down_scale: [1, 1, 2]        # voxel merging after a block, (x, y, z)
  output_window: [13, 13, 2]
  output_group_size: 256
  drop_path: 0.2
  mamba:
    d_state: 16
    d_conv: 4
    expand: 2
  voxel_generation:
    enabled: true
    ratio: 0.2
    offsets: [[-1, -1, 0], [1, 1, 0], [1, -1, 0], [-1, 1, 0]]   # (x, y, z)
temporal:
  enabled: false
  num_frames: 4
  max_gap: 2.0               # seconds
bev:
  layer_nums: [1, 2, 2]
  layer_strides: [1, 2, 2]
  num_filters: [128, 128, 256]
  upsample_strides: [0.5, 1, 2]
  num_upsample_filters: [128, 128, 128]   # -> 384 channels at 180 x 180
