"""sloshplan.stages."""
