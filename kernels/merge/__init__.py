"""Scatter-merge of coords: optional integer down-scale, then unique coords and the inverse index."""
