"""unilion: UniLION on portable Warp/Taichi sparse-3D kernels (CPU and CUDA from one source)."""

__version__ = "0.1.0"
