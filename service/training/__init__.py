"""Training the learned occupancy predictor: dataset cache, the paper's modular phases, evaluation."""
