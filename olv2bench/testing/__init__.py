"""Test helpers kept apart from the engine: the slow reference oracle and the scene generator."""
