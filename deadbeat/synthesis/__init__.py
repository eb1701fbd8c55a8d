"""synthesis layer."""

__all__: list[str] = []
