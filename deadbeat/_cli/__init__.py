"""Private: the command modules behind ``deadbeat.cli``, one per layer."""
