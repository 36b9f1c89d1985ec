"""Experiments: drivers that combine the library's stages (the Table II reproduction, the demo)."""
