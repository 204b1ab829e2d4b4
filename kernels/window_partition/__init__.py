"""3D sparse window partition: sort voxels in X and Y order within windows, and group them by G."""
