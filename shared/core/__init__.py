"""The bottom of the pure core: input errors, validation, ranges, interval arithmetic, a small cache."""
