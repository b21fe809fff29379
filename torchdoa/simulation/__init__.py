"""``torchdoa simulate``: labelled binaural datasets.

``hrir`` (heads: SOFA, spherical, varied, interpolated), ``room`` (image sources and
the diffuse tail), ``render`` (moving sources, turning heads), ``sources`` (speech,
noise and robot sounds), ``scene`` (the scene distribution, one recording, a dataset).
"""
