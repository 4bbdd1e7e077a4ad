"""hal/tools."""
