"""The networks of the paper (eq. 1-4, 9) and their checkpoints."""
