"""Training, and the evaluations: the paper's (eq. 6-8), the motion against the capture, the one-step fit."""
