"""Data: the sample schema, the procedural driving world (built-in default), the nuScenes loader,
augmentation and batching. Sits above ``unilion.model``."""
