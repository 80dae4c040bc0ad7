"""CALVIN figures: the picture of scripted play data (``show``)."""
