"""Dynamic voxelization: points -> unique voxel coords (sorted by key), point->voxel index, counts."""
