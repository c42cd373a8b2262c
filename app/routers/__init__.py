"""One router per concern: predict, health, models, scenes, metrics."""
