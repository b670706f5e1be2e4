"""CMG-Net estimator (filled in by the CMG-Net module)."""
