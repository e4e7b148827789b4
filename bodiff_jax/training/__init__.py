"""Training: the training loop, its clock and log, the losses, checkpoints and the
multi-process setup."""
