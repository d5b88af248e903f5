"""The physical world and its description: primitives, tasks, cell, safety, sim."""
