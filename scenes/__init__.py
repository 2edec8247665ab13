"""Scenes: bundled USD tabletop scenes and the code that generates, simulates and renders them."""
