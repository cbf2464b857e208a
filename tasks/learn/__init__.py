"""Training code (not a pipeline stage): the learned MVS network's training and export."""
