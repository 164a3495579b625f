"""The cartrig server: FastAPI REST and live stream, the operator page, and the viser view."""
