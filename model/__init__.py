"""``nn.Module``s of UniLION, built on ``unilion.autograd`` only."""
