"""The learned placement policy: the candidate-Q network, Rainbow with demonstrations, training, checkpoints."""
