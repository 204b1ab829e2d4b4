# UniLION LiDAR + camera + temporal memory (LCT), base image backbone Swin-T at 384x1056: the paper's
# headline model (nuScenes val NDS 75.4). The same weights serve L, LT and LC at call time.
base: paper_lc
name: paper_lct
camera:
  backbone: swin_t
  image_size: [384, 1056]
temporal:
  enabled: true
