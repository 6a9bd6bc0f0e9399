"""`cerevla-eval` (`cli`): paired evaluation of the execution modes (`evaluate`), the closed-loop
threshold choice (`tune`), the reports (`report`) and the real-arm table from run logs
(`run_report`). Episodes run where `cerevla_data.rollout.pool` puts them."""
