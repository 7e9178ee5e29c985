"""sloshplan.robot."""
