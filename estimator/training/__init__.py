"""Training of the OPFormer estimator: data generation, supervision, loss and the training loop."""
