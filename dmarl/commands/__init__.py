"""CLI command groups; each module defines ``register(app)`` (imports stay lazy)."""
