"""Camera lift with top-K depth: image features to camera voxels."""
