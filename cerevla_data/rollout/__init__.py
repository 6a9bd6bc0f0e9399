"""Jobs that drive the simulators through the one tick step: the episode runner (`runner.Runner`),
frames straight from rollouts (`frames`), and the checks built on it: the twin's and LIBERO's
exact-restore check (`twin_check`, `libero_check`) and the estimator's error-model calibration
(`error_calibration`)."""
