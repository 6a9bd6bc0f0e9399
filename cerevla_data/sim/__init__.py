"""The simulated SO-101 twin: scene (MjSpec), physics with exact snapshots, tasks, policies."""
