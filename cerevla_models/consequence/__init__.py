"""CereVLA's consequence layer: the governor's veto rule (`governor`), its thresholds
(`thresholds`), the 21 features computed online (`online_features`) and the per-tick evaluator
that joins H1, H5 and the governor (`evaluator.GovernedEvaluator`)."""
