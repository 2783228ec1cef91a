"""Vision stages: content area, tooltip localization, stereo, preprocessing, metrics."""
