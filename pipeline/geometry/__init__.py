"""Pure array functions: point checks, kNN and PCA of neighbourhoods, mesh sampling, built-in shapes,
closest points and metrics."""
