"""CLI commands that wire the components together (the top layer)."""
