"""console layer (see docs/ARCHITECTURE.md)."""
