"""sessions layer (see docs/ARCHITECTURE.md)."""
