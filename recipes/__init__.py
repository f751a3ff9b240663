"""Runnable JOPAT recipes (TorchRL ``sota-implementations`` style): see ``docs/recipes.md``."""
