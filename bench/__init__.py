import shared  # noqa: F401  (before numpy: one BLAS thread, shared/__init__.py)
