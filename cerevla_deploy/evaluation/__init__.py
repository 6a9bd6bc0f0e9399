"""`cerevla-eval`: paired evaluation of the execution modes (`evaluate`), where its episodes run
(`episode_pool`), the closed-loop threshold choice (`tune`), the reports (`report`) and the
real-arm table from run logs (`run_report`)."""
