"""Names of the output columns, for every reader of rows (live, ROS, latency, compare).

The streaming module's rows stay a ``(k, 5)`` tensor for the robot; these name its
columns, so no reader indexes them by position.
"""
ROW_COLUMNS = ("time_s", "itd_s", "azimuth_rad", "ratio", "good")
TIME, ITD, AZIMUTH, RATIO, GOOD = range(len(ROW_COLUMNS))
N_COLUMNS = 5  # len(ROW_COLUMNS), as an int TorchScript can read
# The track CSV's header: the same columns, the azimuth in degrees.
TRACK_HEADER = ("time_s", "itd_s", "azimuth_deg", "ratio", "good")
