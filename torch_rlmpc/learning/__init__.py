"""The learning layer: Q-learning with system identification (trainer, config, steps, logging)."""
