"""The procedural driving world: a deterministic town, its agents and ego, and the sensors that render it."""
