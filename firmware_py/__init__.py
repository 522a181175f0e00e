"""bfly package."""
