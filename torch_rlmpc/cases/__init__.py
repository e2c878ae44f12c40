"""The case studies: the paper's plant and the point mass; each registers its preset on import."""
