"""hardware layer."""

__all__: list[str] = []
