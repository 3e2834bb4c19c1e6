"""Two-stage training (paper Sec. 3.1): the Lightning module, the run, the prediction grid."""
