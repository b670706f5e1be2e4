"""The application: the CLI, recipes, compare with its plots and report, training and evaluation
front ends."""
