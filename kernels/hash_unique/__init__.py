"""Voxel hashing: unique int64 keys with inverse index and counts (negative keys are 'no voxel')."""
