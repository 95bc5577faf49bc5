"""The parameter server: wire protocol, gradient application, checkpoints, stats, metrics."""
