"""Evaluation of guidance rules on CubeTouch layouts (needs the ``bench`` extra)."""
