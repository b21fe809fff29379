"""Names of the output columns, for every reader of rows (live, ROS, latency, compare).

The streaming module's rows are a ``(k, 6)`` tensor for the robot; these name its
columns, so no reader indexes them by position. ``confidence`` (the timing method's
peak over its strongest rival, :func:`torchdoa.functional.itd.peak_ratio`) came last,
so readers of the first five columns of earlier releases read the same numbers.
"""
ROW_COLUMNS = ("time_s", "itd_s", "azimuth_rad", "ratio", "good", "confidence")
TIME, ITD, AZIMUTH, RATIO, GOOD, CONFIDENCE = range(len(ROW_COLUMNS))
N_COLUMNS = 6  # len(ROW_COLUMNS), as an int TorchScript can read
# The track CSV's header: the same columns, the azimuth in degrees.
TRACK_HEADER = ("time_s", "itd_s", "azimuth_deg", "ratio", "good", "confidence")
