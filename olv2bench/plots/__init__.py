"""Pictures: bird's-eye views of frames and metrics across checkpoints (matplotlib, the [plot] extra)."""
