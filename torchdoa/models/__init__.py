"""The learned models the package ships (``weighting.pt``, ``selector.pt``) and their
file format (:mod:`torchdoa.models.files`)."""
