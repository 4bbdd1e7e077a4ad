"""hal/runtime."""
