"""policy layer (see docs/ARCHITECTURE.md)."""
