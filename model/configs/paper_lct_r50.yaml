# UniLION LCT with the light image backbone: ResNet-50 at 256x704.
base: paper_lc
name: paper_lct_r50
temporal:
  enabled: true
