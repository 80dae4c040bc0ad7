"""CALVIN data: play collection (``ldmg calvin collect``), training windows, rendered frames
(``ldmg calvin frames``) and the guidance sets (``ldmg calvin sets``).
"""
