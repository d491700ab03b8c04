"""The digital twin: PCA of shapes, Chebyshev toolpaths, deep Koopman with control, RLS of B."""
