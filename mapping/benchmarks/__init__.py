"""The benchmark suite behind ``euclid-slam bench``: one module per benchmark family."""
