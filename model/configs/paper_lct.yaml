# UniLION LiDAR + camera + temporal memory (LCT), base image backbone Swin-T at 384x1056: the paper's
# headline model (nuScenes val NDS 75.4). The same weights serve L, LT and LC at call time.
base: paper_lc
name: paper_lct
camera:
  backbone: swin_t
  image_size: [384, 1056]
temporal:
  enabled: true
backbone3d:
  # Recompute each 3D block in the backward: a batch-2 training step on an H100 takes 24.6 GB instead of 44.8 GB,
  # at 22 % more time a step (bench/RESULTS.md, 2026-12-14). paper_lc's 23.8 GB fits 40 GB without it.
  checkpoint_blocks: true
