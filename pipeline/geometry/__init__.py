"""Pure array functions: points checks, kNN and PCA of neighbourhoods, mesh sampling, built-in shapes, closest points, metrics."""
