"""hal/arm."""
