"""H5, the interval classifier: the ridge fit and its numpy scorer (`classifier`), the saved
artifact (`artifact`) and the feature contract it was fitted under (`contract`). No torch."""
