"""CALVIN training: the base policy and h_theta recipes (``recipes``), the image phi and h_theta
on its latents (``image``), and ``ldmg calvin train`` (``train``).
"""
