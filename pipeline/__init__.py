"""sloshplan.pipeline."""
