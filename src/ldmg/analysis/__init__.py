"""Analyses of the sampling loop that need no benchmark (``same_k``: the ideal denoiser
under DynaGuide's same-k repeats)."""
