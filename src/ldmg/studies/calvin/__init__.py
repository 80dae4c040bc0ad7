"""CALVIN studies: the guidance-scale sweep, the alpha diagnostic and the comparison of the
primitives rebuild with CALVIN's own files.
"""
