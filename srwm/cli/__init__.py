"""Console entry points: the only modules that import several stages at once (DESIGN §2)."""
