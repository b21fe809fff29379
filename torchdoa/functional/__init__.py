"""Pure tensor ops, no parameter records and no I/O: framing, correlation and the peak
(:mod:`~torchdoa.functional.itd`), head models, envelope, SRMR, onsets and selection
(:mod:`~torchdoa.functional.voice`), the causal noise estimate and the noise-aware GCC
(:mod:`~torchdoa.functional.noise`), metrics and the count algebra."""
from .counts import counts_from_tables, pair_counts, sorted_tables
from .framing import FrameGeometry, frame_geometry, frame_signal, frame_times, history_frames
from .head import azimuth_from_itd, free_field_azimuth, itd_from_azimuth, woodworth_azimuth
from .itd import (
                  correlate,
                  cross_spectrum,
                  frame_spectra,
                  frequency_band,
                  gcc,
                  gcc_phat,
                  gcc_scot,
                  itd,
                  lag_basis,
                  lags_from_cross_spectrum,
                  max_lag,
                  peak_lag,
                  peak_ratio,
                  soft_peak_lag,
                  xcorr,
)
from .metrics import angular_error, frame_counts, label_frames, objectives_from_counts, scores
from .noise import (
                  decayed_sums,
                  noise_frames,
                  noise_subtracted_phat,
                  snr_weighted_phat,
                  track_noise,
                  whitened_gcc,
)
from .voice import power_onset_ratio, select_frames, soft_select_frames, srmr_ratio

__all__ = ["counts_from_tables", "pair_counts", "sorted_tables", "FrameGeometry", "frame_geometry",
           "frame_signal", "frame_times", "history_frames", "azimuth_from_itd",
           "free_field_azimuth", "itd_from_azimuth", "woodworth_azimuth", "correlate",
           "cross_spectrum", "frame_spectra", "frequency_band", "gcc", "lag_basis",
           "lags_from_cross_spectrum",
           "gcc_phat", "gcc_scot", "itd", "max_lag", "peak_lag", "peak_ratio", "soft_peak_lag", "xcorr",
           "angular_error", "frame_counts", "label_frames", "objectives_from_counts", "scores",
           "power_onset_ratio", "select_frames", "soft_select_frames", "srmr_ratio",
           "decayed_sums", "noise_frames", "noise_subtracted_phat", "snr_weighted_phat",
           "track_noise", "whitened_gcc"]
