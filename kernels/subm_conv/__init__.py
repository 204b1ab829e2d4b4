"""Submanifold sparse 3D convolution: kernel map (rulebook) by hashing, gather-GEMM-scatter."""
