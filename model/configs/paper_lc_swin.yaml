# UniLION LC with the base image backbone: Swin-T at 384x1056 (paper section 4.1).
base: paper_lc
name: paper_lc_swin
camera:
  backbone: swin_t
  image_size: [384, 1056]
