"""Labels for H5: counterfactual replays, H1 providers and the 21-d feature table xi_t."""
