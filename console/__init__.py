"""console layer (see docs/ARCHITECTURE.md; its decisions are docs/decisions/0057-0075)."""
