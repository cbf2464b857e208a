"""Synthesis phase: new views of the scene from depth maps (``synthesize``)."""
