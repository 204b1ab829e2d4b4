"""Segment reduction of rows into segments (sum, mean, max) and the row gathers its gradients use."""
